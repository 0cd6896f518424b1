"""Global consistency after registration: a pose graph of keyframes with navigation,
ICP and loop-closure edges, optimised by open3d, its corrections spread to every frame."""
