"""Clock-offset benchmark: offsets injected into simulated recordings, recovered by
``tofmap.sync_offset.estimate_time_offset`` (defaults), one table.

    python benchmarks/sync_offset.py [--quick] [--tum [FOLDER]] [--work DIR]

Rows: the hand-held ``wiggle`` (120 frames, 2 s still) with −80, −30, 0, +45, +80 ms
injected (seeds 31–35), and every other scenario over its whole motion (2 s still
period; ``flight`` 250 frames, ``workspace`` 415, ``yaw-holds`` 795, ``hallway`` 760)
with +45 ms (seed 36). ``--quick``: the wiggle rows only. The simulator's camera clock
runs the injected offset ahead while recording.toml says 0 (not known), so the search
is 0 ± 0.5 s. Columns: the estimate, its error, σ (and its statistical part), the
error in σ, the correlation peak, and the wall time of the estimate (ICP odometry +
matching; the simulation excluded) with frames per second.

``--tum`` adds a check on real depth frames: ``../shared/data/tum_fr1_xyz_a`` has no
gyro, so its motion-capture ground truth stands in for the gyro's attitude (the same
``match_rotations``): the offset found is the depth camera's clock against the
motion capture's, not a navdata clock, and no reference value is known.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from tofmap.read.recording import open_recording
from tofmap.sim import SimConfig, simulate
from tofmap.sync_offset import estimate_time_offset

WIGGLE = [(-0.080, 31), (-0.030, 32), (0.0, 33), (0.045, 34), (0.080, 35)]
OTHERS = [("flight", 250), ("workspace", 415), ("yaw-holds", 795), ("hallway", 760)]
TUM_DEFAULT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "tum_fr1_xyz_a"


def run(scenario: str, frames: int, offset: float, seed: int, work: Path) -> str:
    cfg = SimConfig()
    cfg = replace(cfg, clock=replace(cfg.clock, camera_offset_s=offset),
                  camera=replace(cfg.camera, write_amplitude=False))
    folder = simulate(scenario, work / f"{scenario}_{seed}", seed=seed, still_s=2.0, frames=frames, config=cfg)
    t0 = time.perf_counter()
    est = estimate_time_offset(open_recording(folder))
    took = time.perf_counter() - t0
    head = f"| {scenario} | {frames} | {offset * 1e3:+.0f} |"
    tail = f" {took:.1f} s ({frames / took:.1f} frames/s) |"
    if not est.observable:
        return head + " not observable | | | | |" + tail + "  " + "; ".join(est.notes)
    err = est.offset_s - offset
    return (head + f" {est.offset_s * 1e3:+.2f} | {err * 1e3:+.2f} | {est.sigma_s * 1e3:.2f} "
            f"({est.sigma_stat_s * 1e3:.2f}) | {err / est.sigma_s:+.2f} | {est.correlation_peak:.4f} |" + tail)


def run_tum(folder: Path) -> str:
    """ICP odometry of the TUM frames matched against the motion capture's rotations."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    from tofmap.sync_offset import match_rotations, odometry_body_rotations

    if not folder.is_dir():
        return f"| tum fr1_xyz | – | – | skipped: {folder} is not there | | | | | |"
    rec = open_recording(folder)
    t0 = time.perf_counter()
    t, R_body, accepted = odometry_body_rotations(rec)
    gt = rec.ground_truth
    R_BC = Rotation.from_matrix(rec.camera.T_body_camera[:3, :3])
    est = match_rotations(t, R_body, accepted, gt.t, gt.rotations * R_BC.inv(), np.diff(gt.t))
    took = time.perf_counter() - t0
    if not est.observable:
        return f"| tum fr1_xyz (vs mocap) | {len(t)} | ? | not observable | | | | | {took:.1f} s |"
    return (f"| tum fr1_xyz (vs mocap) | {len(t)} | ? | {est.offset_s * 1e3:+.2f} | ? | {est.sigma_s * 1e3:.2f} "
            f"({est.sigma_stat_s * 1e3:.2f}) | ? | {est.correlation_peak:.4f} | {took:.1f} s "
            f"({len(t) / took:.1f} frames/s) |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the wiggle rows only")
    ap.add_argument("--tum", nargs="?", type=Path, const=TUM_DEFAULT, default=None, metavar="FOLDER",
                    help="add the real TUM frames against their motion capture (default folder: "
                         "../shared/data/tum_fr1_xyz_a next to the repository)")
    ap.add_argument("--work", type=Path, default=None, help="folder for the simulated recordings (default: temporary)")
    args = ap.parse_args()
    rows = [("wiggle", 120, off, seed) for off, seed in WIGGLE]
    if not args.quick:
        rows += [(name, frames, 0.045, 36) for name, frames in OTHERS]
    print("| recording | frames | injected ms | estimate ms | error ms | σ ms (statistical) | error/σ | "
          "correlation | time |")
    print("|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory(dir=args.work) as tmp:
        for row in rows:
            print(run(*row, Path(tmp)), flush=True)
    if args.tum is not None:
        print(run_tum(args.tum), flush=True)


if __name__ == "__main__":
    main()
