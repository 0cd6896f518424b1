"""Pose-graph benchmark: method 4 with and without the graph stage, in one run.

    python benchmarks/posegraph.py [SCENARIO ...] [--work DIR] [--markdown]

SCENARIO: simulated scenarios (``tofmap.sim.SCENARIOS``; default ``loop``), simulated
into ``--work`` (a temporary folder by default) with seed 1 and a 3 s still period
(the navigation calibrates its gyro on it). Per recording: ``register_recording``
(method 4, ``MapConfig(map="voxel", mesh="none")``: voxel means, no TSDF; no progress bars) and ``write_run``; then
``tofmap.graph.run.optimise_run`` and the corrected trajectory written beside it.
Both trajectories are evaluated by ``tofmap.evaluation.run.evaluate_run`` against the
recording's ground truth (body poses turned into camera poses, the known camera offset
0: the simulation's true +12 ms is not used): ATE RMSE (SE(3)-aligned), end-point error
(first-pose aligned), and the end yaw error (deg, final body yaw after first-pose
alignment). Cost: the graph stage's wall time (keyframe clouds re-prepared, edges,
loop verification, optimisation, spreading) as % of the registration's
(navigation + registration and mapping); re-mapping at the corrected poses
(``rebuild_map``) is timed separately.
"""
from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation


def end_yaw_error_deg(out: Path, gt_file: Path, T_bc: np.ndarray) -> float:
    """|final body yaw − ground truth's| after first-pose alignment (deg)."""
    from tofmap.evaluation.run import _body_to_camera
    from tofmap.evaluation.trajectory import align_trajectory, associate
    from tofmap.trajectory import read_tum

    est = read_tum(out / "trajectory.tum")
    gt = _body_to_camera(read_tum(gt_file), T_bc)
    est_m, gt_m = associate(est, gt)
    aligned, _ = align_trajectory(est_m, gt_m, "first")
    R_cb = Rotation.from_matrix(np.asarray(T_bc)[:3, :3]).inv()
    yaw_e = (aligned.rotations[-1] * R_cb).as_euler("ZYX")[0]
    yaw_g = (gt_m.rotations[-1] * R_cb).as_euler("ZYX")[0]
    return float(abs(np.degrees(math.remainder(yaw_e - yaw_g, 2 * math.pi))))


def run_one(scenario: str, work: Path) -> list[dict]:
    from tofmap.evaluation.run import evaluate_run
    from tofmap.graph.run import optimise_run, rebuild_map
    from tofmap.read.recording import open_recording
    from tofmap.registration.methods import RegistrationConfig
    from tofmap.registration.pipeline import MapConfig, register_recording, write_run
    from tofmap.sim import simulate
    from tofmap.trajectory import write_tum

    path = work / scenario
    if not path.exists():
        simulate(scenario, path, seed=1, still_s=3.0)
    rec = open_recording(path)
    reg_cfg, map_cfg = RegistrationConfig(method=4), MapConfig(map="voxel", mesh="none")
    started = time.perf_counter()
    run = register_recording(rec, reg_cfg, map_cfg, progress=False)
    t_reg = run.timings_s["navigation"] + run.timings_s["registration_and_mapping"]
    write_run(work / f"{scenario}-m4", run, rec, reg_cfg, map_cfg, started)
    t0 = time.perf_counter()
    result = optimise_run(rec, run, reg_cfg=reg_cfg)
    t_graph = time.perf_counter() - t0
    out_g = work / f"{scenario}-m4-graph"
    out_g.mkdir(exist_ok=True)
    write_tum(out_g / "trajectory.tum", result.trajectory, comment="method 4 + pose graph: world <- camera")
    t1 = time.perf_counter()
    rebuild_map(rec, result.trajectory.matrices(), map_cfg, reg_cfg)
    t_map = time.perf_counter() - t1
    rows = []
    gt_file, T_bc = path / "groundtruth.tum", rec.camera.T_body_camera
    for name, out in (("method 4", work / f"{scenario}-m4"), ("method 4 + graph", out_g)):
        ev = evaluate_run(out, gt_file, gt_frame="body", T_body_camera=T_bc, time_offset=rec.camera_offset_s,
                          plot=False)
        row = {"recording": scenario, "frames": len(rec.frames), "method": name, "ate_m": ev["ate_rmse_m"],
               "end_m": ev["drift"]["end_error_m"], "path_m": ev["drift"]["path_length_m"],
               "yaw_deg": end_yaw_error_deg(out, gt_file, T_bc)}
        if out is out_g:
            acc = result.accepted_loops
            row.update(keyframes=len(result.keyframes), candidates=len(result.loops), loops=len(acc),
                       rejected_verify=sum(not lp["verified"] for lp in result.loops),
                       rejected_optimiser=sum(lp["verified"] and not lp["kept_by_optimiser"] for lp in result.loops),
                       graph_s=t_graph, graph_pct=100 * t_graph / t_reg, remap_s=t_map, reg_s=t_reg,
                       timings={k: round(v, 2) for k, v in result.timings_s.items()})
        rows.append(row)
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("scenarios", nargs="*", default=["loop"])
    p.add_argument("--work", type=Path)
    args = p.parse_args()
    work = args.work or Path(tempfile.mkdtemp(prefix="tofmap-posegraph-"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"work folder {work}")
    print("| recording | frames | method | ATE RMSE m | end-point error m | end yaw err ° | keyframes | loops "
          "accepted / candidates (rejected by ICP, by optimiser) | graph s (% of registration) | re-map s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for sc in args.scenarios:
        for r in run_one(sc, work):
            extra = ("| | | |" if "loops" not in r else
                     f"| {r['keyframes']} | {r['loops']} / {r['candidates']} ({r['rejected_verify']}, "
                     f"{r['rejected_optimiser']}) | {r['graph_s']:.1f} ({r['graph_pct']:.0f} % of {r['reg_s']:.1f}) "
                     f"| {r['remap_s']:.1f} |")
            print(f"| {r['recording']} | {r['frames']} | {r['method']} | {r['ate_m']:.4f} | {r['end_m']:.4f} | "
                  f"{r['yaw_deg']:.2f} " + extra, flush=True)
            if "timings" in r:
                print(f"<!-- graph stage timings {r['timings']} -->", flush=True)


if __name__ == "__main__":
    main()
