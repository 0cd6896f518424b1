"""What checked, canonical I/O costs (docs/runs.md): each of tofmap's writers and strict
readers beside the plain library call it replaces, measured in the same run (best of N),
and their ratio.

- map cloud (binary PLY and PCD, points sorted, size checked) against open3d's writer;
- mesh (PLY, OBJ, GLB: canonical order, read back) against trimesh's export alone;
- frames: a simulated recording's .npz frames read strictly (every array checked)
  against ``numpy.load``; TUM fr1_xyz depth PNGs (../shared/data, where present)
  decoded strictly against open3d's reader.
    python benchmarks/checked_io.py [--points 1000000] [--repeat 3]
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np
import open3d as o3d

from parse_navdata import best_of  # benchmarks/ is the script's folder
from tofmap.export import to_trimesh, write_mesh, write_point_cloud
from tofmap.read.frames_npz import NpzFrames
from tofmap.read.png import read_png
from tofmap.sim import simulate

TUM = Path(__file__).resolve().parents[2] / "shared" / "data" / "tum_fr1_xyz_a"


def line(what: str, ours: float, plain: float, plain_name: str) -> str:
    return f"{what:34s} tofmap {ours * 1e3:8.1f} ms   {plain_name} {plain * 1e3:8.1f} ms   ratio {ours / plain:5.2f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000, help="points of the map cloud")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    work = Path(tempfile.mkdtemp(prefix="tofmap-bench-io-"))

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(rng.uniform(-5, 5, (args.points, 3))))
    cloud.normals = o3d.utility.Vector3dVector(rng.normal(size=(args.points, 3)))
    print(f"map cloud: {args.points} points with normals")
    for ext in ("ply", "pcd"):
        ours = best_of(lambda: write_point_cloud(work / f"map.{ext}", cloud), args.repeat)
        plain = best_of(lambda: o3d.io.write_point_cloud(str(work / f"o3d.{ext}"), cloud), args.repeat)
        print(line(f"  write map.{ext}", ours, plain, "open3d"))

    mesh = o3d.geometry.TriangleMesh.create_sphere(radius=1.0, resolution=300)
    mesh.compute_vertex_normals()
    print(f"mesh: {len(mesh.vertices)} vertices, {len(mesh.triangles)} triangles")
    tm = to_trimesh(mesh)
    for ext in ("ply", "obj", "glb"):
        ours = best_of(lambda: write_mesh(work / f"mesh.{ext}", mesh), args.repeat)
        plain = best_of(lambda: tm.export(str(work / f"trimesh.{ext}"), file_type=ext), args.repeat)
        print(line(f"  write mesh.{ext}", ours, plain, "trimesh"))

    rec = simulate("workspace", work / "rec", seed=1, frames=40, still_s=1.0)
    frames = NpzFrames(rec / "frames")
    files = sorted((rec / "frames").glob("*.npz"))
    ours = best_of(lambda: [frames[k].points() for k in range(len(frames))], args.repeat) / len(frames)
    plain = best_of(lambda: [dict(np.load(f)) for f in files], args.repeat) / len(files)
    print(line(f"  read an .npz frame ({len(files)})", ours, plain, "np.load"))

    if TUM.is_dir():
        pngs = sorted((TUM / "depth").glob("*.png"))[:200]
        ours = best_of(lambda: [read_png(p) for p in pngs], args.repeat) / len(pngs)
        plain = best_of(lambda: [np.asarray(o3d.io.read_image(str(p))) for p in pngs], args.repeat) / len(pngs)
        print(line(f"  decode a TUM depth PNG ({len(pngs)})", ours, plain, "open3d"))
    else:
        print(f"  TUM depth PNGs: {TUM} not here, skipped")


if __name__ == "__main__":
    main()
