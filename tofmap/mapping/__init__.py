"""The map: a voxel map of registered points and TSDF / Poisson meshes."""
from tofmap.mapping.mesh import TsdfMesher, poisson_mesh
from tofmap.mapping.voxel_map import VoxelMap

__all__ = ["TsdfMesher", "VoxelMap", "poisson_mesh"]
