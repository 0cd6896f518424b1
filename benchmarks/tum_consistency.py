"""How well the TUM fr1_xyz depth images agree with each other at a set of camera poses:
at the ground truth (and at it shifted in time) against tofmap's own trajectories.

    python benchmarks/tum_consistency.py [--tum DIR] [--trajectory FILE ...] [--every N]

Registration and pose graphs can only move a trajectory towards poses at which the depth
images agree better. This script measures that agreement directly, without the
registration: for every N-th frame i, its points are put into the world at pose i and
compared with a map of the other frames (every 2nd, only those ≥ ``--gap`` s away from
frame i, so frame i and its neighbours never vote for their own pose), also put into the
world at their poses. The figure is the RMS (and median) point-to-plane distance of
frame i's points within 2 cm of the map (normals from the map, 2 cm radius, 5 mm voxels).
A lower figure means the depth data prefers those poses.

Pose sets: the ground truth at the depth timestamps, and shifted by ``--offsets`` (s;
the truth interpolated that much later); tofmap's method 4 (``tofmap register``,
run here) and ``--global``; any ``--trajectory`` TUM files (world ← camera, depth
timestamps). Printed with each: its ATE against the ground truth (for the shifted
ground truth: the ATE a clock offset alone makes). Also printed: the depth multipliers per 32 × 32-pixel block that would put each point on the map of the
other frames at the ground-truth poses (what a depth self-calibration could learn there).
"""
from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

REPO = Path(__file__).resolve().parents[1]
TUM_DEFAULT = REPO.parent / "shared" / "data" / "tum_fr1_xyz_a"


def frame_points(frames, stride: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Every frame's valid points (camera frame, m), every ``stride``-th pixel, and their
    (row, column) on that pixel grid."""
    points, pixels = [], []
    for i in range(len(frames)):
        grid = frames[i].xyz[::stride, ::stride]
        ok = np.isfinite(grid).all(axis=2)
        points.append(grid[ok].astype(float))
        pixels.append(np.argwhere(ok))
    return points, pixels


def leave_out_matches(points: list[np.ndarray], t: np.ndarray, poses: np.ndarray, every: int, gap_s: float,
                      gate_m: float = 0.02):
    """For every ``every``-th frame i: the map of every 2nd frame ≥ ``gap_s`` away in time
    (world points at their ``poses``, (N, 4, 4) world ← camera; 5 mm voxels, normals from
    a 2 cm radius) and frame i's points within ``gate_m`` of it. Yields (i, mask of
    frame i's points matched, their world points, the matched map points, their normals)."""
    world = [p @ T[:3, :3].T + T[:3, 3] for p, T in zip(points, poses)]
    for i in range(every // 2, len(points), every):
        others = [world[j] for j in range(0, len(points), 2) if abs(t[j] - t[i]) >= gap_s]
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(others)))
        cloud = cloud.voxel_down_sample(0.005)
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.02, max_nn=30))
        m, n = np.asarray(cloud.points), np.asarray(cloud.normals)
        d, k = cKDTree(m).query(world[i], distance_upper_bound=gate_m)
        ok = np.isfinite(d)
        yield i, ok, world[i][ok], m[k[ok]], n[k[ok]]


def leave_out_residuals(points: list[np.ndarray], t: np.ndarray, poses: np.ndarray, every: int,
                        gap_s: float) -> np.ndarray:
    """Point-to-plane distances (m) of every ``every``-th frame's points (at its pose) to
    the map of the frames ≥ ``gap_s`` away (at theirs): ``leave_out_matches``."""
    res = [np.abs(np.einsum("ij,ij->i", p - q, n)) for _, _, p, q, n in
           leave_out_matches(points, t, poses, every, gap_s)]
    return np.concatenate(res)


def depth_multipliers(points: list[np.ndarray], pixels: list[np.ndarray], t: np.ndarray, poses: np.ndarray,
                      every: int, gap_s: float, block: int) -> np.ndarray:
    """Per block of ``block`` × ``block`` grid cells: the median factor by which a
    point's depth would have to be scaled (along its ray) to lie on the map of the frames
    ≥ ``gap_s`` away, all at ``poses``; NaN where a block has < 20 samples. Rays at < 17°
    to the surface are left out."""
    ratios, where = [], []
    for i, ok, _, q, n in leave_out_matches(points, t, poses, every, gap_s, gate_m=0.03):
        R, c = poses[i][:3, :3], poses[i][:3, 3]
        ray = points[i][ok] @ R.T                       # world direction × depth, from the camera
        along = np.einsum("ij,ij->i", ray, n)
        keep = np.abs(along) >= 0.3 * np.linalg.norm(ray, axis=1)
        ratios.append((np.einsum("ij,ij->i", q - c, n)[keep]) / along[keep])
        where.append(pixels[i][ok][keep] // block)
    ratios, where = np.concatenate(ratios), np.concatenate(where)
    shape = where.max(axis=0) + 1
    out = np.full(shape, np.nan)
    flat = where[:, 0] * shape[1] + where[:, 1]
    for b in np.unique(flat):
        sel = ratios[flat == b]
        if len(sel) >= 20:
            out[b // shape[1], b % shape[1]] = np.median(sel)
    return out


def run_tofmap(folder: Path, out: Path, global_graph: bool) -> Path:
    from tofmap.config import RunConfig
    from tofmap.pipeline import register
    from tofmap.read.recording import open_recording
    from tofmap.registration.methods import RegistrationConfig
    from tofmap.mapping.build import MapConfig

    config = RunConfig(registration=RegistrationConfig(method=4), map=MapConfig(mesh="none"), global_graph=global_graph)
    register(open_recording(folder), config, nav_folder=out, started=time.perf_counter()).write(out)
    return out / "trajectory.tum"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tum", default=str(TUM_DEFAULT), help="TUM RGB-D folder (default: %(default)s)")
    ap.add_argument("--trajectory", action="append", default=[], help="more TUM trajectory files to judge")
    ap.add_argument("--offsets", default="-0.06,-0.03,0.03", help="ground-truth time shifts, s (default %(default)s)")
    ap.add_argument("--every", type=int, default=25, help="judge every N-th frame (default %(default)s)")
    ap.add_argument("--gap", type=float, default=1.0, help="s between a judged frame and its map (default %(default)s)")
    ap.add_argument("--stride", type=int, default=4, help="pixel stride of the points (default %(default)s)")
    args = ap.parse_args(argv)

    from tofmap.errors import TofmapError
    from tofmap.evaluation.trajectory import ate
    from tofmap.read.tum_rgbd import TumDepthFrames
    from tofmap.trajectory import Trajectory, read_tum

    folder = Path(args.tum)
    if not (folder / "depth.txt").exists():
        print(f"skipped: {folder} has no depth.txt (a TUM RGB-D folder is needed)")
        return 0
    frames = TumDepthFrames(folder)
    t = np.asarray(frames.timestamps, float)
    gt = read_tum(folder / "groundtruth.txt")
    truth = gt.interpolate(t)
    offsets = [float(s) for s in args.offsets.split(",") if s.strip()]

    print(f"# {folder.name}: {len(t)} frames; judged every {args.every}th, map ≥ {args.gap} s away")

    given = {}
    for path in args.trajectory:   # checked before the registrations below
        try:
            traj = read_tum(path)
        except TofmapError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        if len(traj) != len(t) or not np.allclose(traj.t, t):
            print(f"error: {path}: its times are not the {len(t)} depth timestamps of {folder}", file=sys.stderr)
            return 2
        given[path] = traj.matrices()

    sets = {"ground truth": truth.matrices()}
    sets.update({f"ground truth {1000 * s:+.0f} ms": gt.interpolate(t + s).matrices() for s in offsets})
    with tempfile.TemporaryDirectory() as work:
        for name, graph in (("tofmap method 4", False), ("tofmap method 4 --global", True)):
            started = time.perf_counter()
            traj = read_tum(run_tofmap(folder, Path(work) / name.replace(" ", "_"), graph))
            print(f"# {name}: registered in {time.perf_counter() - started:.0f} s", flush=True)
            sets[name] = traj.matrices()
    sets.update(given)

    points, pixels = frame_points(frames, args.stride)
    print("| poses | ATE cm | residual RMS mm | median mm | points |")
    print("|---|---|---|---|---|")
    for name, poses in sets.items():
        a = 100 * ate(Trajectory.from_matrices(t, poses), truth)["rmse"]
        r = leave_out_residuals(points, t, poses, args.every, args.gap)
        print(f"| {name} | {a:.2f} | {1000 * np.sqrt(np.mean(r ** 2)):.3f} | {1000 * np.median(r):.3f} | {len(r)} |",
              flush=True)
    m = depth_multipliers(points, pixels, t, sets["ground truth"], args.every, args.gap, block=32 // args.stride)
    print(f"# depth multipliers per 32 × 32-pixel block at the ground-truth poses ({np.isfinite(m).sum()} blocks):"
          f" {np.nanmin(m):.4f} … {np.nanmax(m):.4f}, median {np.nanmedian(m):.4f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
