"""Registration benchmark: tofmap's methods 1–4 and method 4 with the pose graph
(``register --global``) against KISS-ICP and a plain open3d frame-to-frame ICP, all in
one run.

    python benchmarks/registration.py [REC ...] [--quick] [--markdown] [--work DIR] [--only ROW]

Default set (simulated or replayed into a temporary folder in this run, seeds fixed and printed):
``workspace`` (555 frames), ``hallway`` (900), ``flight`` (390), ``door-loop`` (605: out
of the room through its door into a corridor and back; method 4 with and without the
graph only); ``hybrid s1`` and ``hybrid s2``, the real AR.Drone flight
``../shared/data/ardrone2/getExpData7_24_8.mat`` (relative to the repository, or
``--hybrid-source``; skipped with a reason if absent) replayed by
``tofmap.sim.replay.replay`` with camera-noise seeds 1 and 2 (its navdata unchanged, ToF
frames ray-cast at its motion-capture poses; 146 frames, ``--quick``: 30); the bundled
demo recording ``data/demo`` (80 frames, read as ``tofmap register data/demo`` reads it,
also under ``--quick``); the real TUM RGB-D
frames ``../shared/data/tum_fr1_xyz_a`` (relative to the repository; skipped with a
reason if absent) at native 640 × 480 and resampled to 224 × 171; and a memory test:
method 4 (the default) on a 300- and a 3,000-frame workspace recording that end alike
— 30 s of the turn, after a 30 s and a 570 s still period (``--quick``: 60 and 200
frames, 8 s of the turn after 4 s and 32 s). Recordings named on the command line (any
layout with a ground truth) replace the default set; ``--only ROW`` (repeatable) keeps
only those rows of it (a row's name or its first word(s): ``hybrid``, ``tum``, ``memory``).

Every cell is one subprocess (``python benchmarks/registration.py _run SPEC``), so
that time and peak RSS are per run. Per recording:

* methods 1–4 and "method 4 + graph" (``tofmap.register`` + ``Run.write``, what
  ``tofmap register [--global]`` runs, ``MapConfig(mesh="none")``) where the recording
  has navigation in body axes; otherwise method 3 and, with an accelerometer (TUM:
  camera axes, no gyro), method 4 with the accelerometer's tilt as its only prior
  (``tofmap.nav.tilt``) and the same with the graph (ICP information only), and methods
  3 and 4 again with ICP's source subsample drawn from other seeds (``SEED_SPREAD``):
  TUM's ATE target lies within the ±1–2 mm that draw makes, so its verdict (the
  default run's) is printed with the spread;
* KISS-ICP alone (``tofmap.registration.kiss.kiss_odometry`` on the raw frames: KISS-ICP
  does its own range crop and voxelisation), no navigation;
* open3d frame-to-frame point-to-plane ICP: ``tofmap.frames.prepare`` (same
  preprocessing as the methods), each frame registered to the previous one from the
  constant-velocity guess, chained; no local map, no robust kernel, no degeneracy
  handling, no rejection.

Metrics, every cell evaluated as ``tofmap evaluate OUT`` does
(``tofmap.evaluation.run.evaluate_against_recording``): ATE RMSE (m, SE(3)-aligned; where the
ground-truth camera positions are degenerate — a camera turning about its own
centre — translation-only alignment, which for a single ground-truth point is the
SE(3) optimum, marked ``†``; first-pose alignment where they lie on a line, ``‡``); end-point drift (% of the ground-truth path length,
first-pose aligned; ``–`` where the path is < 5 cm) and the end-point error (m); end yaw error (deg, the final
body yaw after first-pose alignment, simulated recordings); wall planarity of the
workspace map (cm, the worst of the four room walls); frames per second end to end
(the run's wall time from opening the recording to the files written, including
reading and preprocessing); the host's CPU steal while the cell ran (% of the machine's
CPU time given to other guests, from /proc/stat: how much of a low frames/s is a shared
host's); the graph stage's share of the wall time (pose graph + the map built at the corrected poses:
``--global`` maps once, after the graph); peak RSS (MB) of the
run's process. After the table: the issue-4 targets, the issue-7
(pose graph) targets, the issue-24 targets (``issue24_targets``: on every row method 4's
ATE ≤ the best of methods 1 and 3 — method 3 where there is no method 1, TUM, whose
difference within the seed spread of methods 3 and 4 counts as a tie; ≤ 0.7 × that on
the simulations workspace, hallway, flight and the hybrid rows; the hybrid rows' ATE
< 3 cm and drift < 1 %; the demo's ATE < 2 cm; TUM's method 4 within 3 % of method 3
or better; method 4 + graph ≤ method 4 wherever both ran), and method 4 against
method 4 + graph per recording.

Clocks: every run is evaluated with the recording's *known* camera offset
(``[clock] camera_offset_s``: 0 for the simulations, whose true +12 ms offset in
``[simulation] camera_offset_s`` is deliberately not used; 0 for TUM).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
TUM_DEFAULT = REPO.parent / "shared" / "data" / "tum_fr1_xyz_a"
SEEDS = {"workspace": 1, "hallway": 2, "flight": 3, "door-loop": 4}
QUICK_FRAMES = {"workspace": 60, "hallway": 60, "flight": 60, "door-loop": 60}
#: the memory test's short and long workspace, (frames, still period s) each, full and --quick:
#: the same last seconds (the turn's first 30 s; --quick: 8 s), so the same mapped volume
MEMORY = {False: ((300, 30.0), (3000, 570.0)), True: ((60, 4.0), (200, 32.0))}
TUM_SIZE = (224, 171)
#: TUM's methods 3 and 4 also run with these source-subsample seeds (``FramePrepConfig.source_seed``;
#: the default run is seed 0): its ATE moves by ±1–2 mm with the draw
SEED_SPREAD = (1000, 2000)
#: the hybrid flight: the real AR.Drone flight's navdata with ToF frames ray-cast at its
#: motion-capture poses (``tofmap.sim.replay``), one row per camera-noise seed
HYBRID_DEFAULT = REPO.parent / "shared" / "data" / "ardrone2" / "getExpData7_24_8.mat"
HYBRID_SEEDS = {"hybrid s1": 1, "hybrid s2": 2}
HYBRID_QUICK_FRAMES = 30
#: the bundled demo recording, read as ``tofmap register data/demo`` reads it
DEMO = REPO / "data" / "demo"
SIMULATIONS = ("workspace", "hallway", "flight")
ROOM = {"x": (-3.0, 3.0), "y": (-2.5, 2.5), "z": (0.0, 2.7)}
RUN_TIMEOUT_S = 1800
BASELINES = True  # --no-baselines: leave out the KISS-ICP and the frame-to-frame cells
#: --aligner: the aligner of tofmap's cells (``RegistrationConfig.aligner``)
ALIGNER = "open3d"
#: --reference: cells of methods 3 and 4 with the other aligner beside the default's
REFERENCE = False
REUSE = False  # --reuse: evaluate the cells an earlier run left in --work instead of running them


# --------------------------------------------------------------------------- runner
def _write_summary(out: Path, rec, kind: str, times: np.ndarray, poses: np.ndarray, started: float,
                   extra: dict | None = None) -> dict:
    from tofmap.atomic import atomic_write_text
    from tofmap.run_files import peak_rss_mb
    from tofmap.trajectory import Trajectory, write_tum

    out.mkdir(parents=True, exist_ok=True)
    traj = Trajectory.from_matrices(times, poses)
    write_tum(out / "trajectory.tum", traj, comment=f"benchmark baseline {kind}: world <- camera, camera clock")
    total = time.perf_counter() - started
    summary = {"recording": str(rec.path), "method": kind, "frames": int(len(poses)),
               "frames_per_second": round(len(poses) / total, 2), "peak_rss_mb": round(peak_rss_mb(), 1),
               "wall_time_s": round(total, 2), **(extra or {})}
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    return summary


def chained(frames, prepare, register) -> tuple[np.ndarray, np.ndarray, int]:
    """Frame-to-frame odometry: each frame's ``prepare(frame)`` (a cloud with a ``size``
    of points) registered to the previous one's from the constant-velocity guess by
    ``register(cloud, previous, guess)`` (the relative pose, or None where it found fewer
    than 10 correspondences: the guess is kept, counted as failed), chained. Returns
    (times, poses T_WC, failed count)."""
    poses, times = [np.eye(4)], []
    prev, rel, failed = None, np.eye(4), 0
    for frame in frames:
        cloud, size = prepare(frame)
        times.append(frame.t)
        if prev is not None:
            got = register(cloud, prev[0], rel) if size >= 10 and prev[1] >= 10 else None
            if got is None:
                failed += 1
            else:
                rel = got
            poses.append(poses[-1] @ rel)
        prev = (cloud, size)
    return np.asarray(times), np.stack(poses), failed


def open3d_frame_to_frame(frames, cfg) -> tuple[np.ndarray, np.ndarray, int]:
    """The baseline: prepared frames, point-to-plane ICP to the previous frame from the
    constant-velocity guess, chained (``chained``)."""
    import open3d as o3d

    from tofmap.frames.prepare import prepare_frame

    reg = o3d.pipelines.registration
    est = reg.TransformationEstimationPointToPlane()
    crit = reg.ICPConvergenceCriteria(max_iteration=30)  # open3d's default

    def prepare(frame):
        cloud = prepare_frame(frame, cfg.frames).cloud
        return cloud, len(cloud.points)

    def register(cloud, previous, guess):
        res = reg.registration_icp(cloud, previous, cfg.icp.max_correspondence_m, guess, est, crit)
        return np.asarray(res.transformation).copy() if len(res.correspondence_set) >= 10 else None

    return chained(frames, prepare, register)


def small_gicp_frame_to_frame(frames, cfg) -> tuple[np.ndarray, np.ndarray, int]:
    """The baseline: small_gicp's own odometry recipe, frame to frame — each frame's raw points
    in the range limits, voxel-grid sampled at 3 cm with covariances from 10 neighbours
    (``small_gicp.preprocess_points``), GICP to the previous frame from the constant-velocity
    guess (2 threads), chained (``chained``)."""
    import small_gicp

    lo, hi = cfg.frames.min_range_m, cfg.frames.max_range_m

    def prepare(frame):
        pts = frame.points().astype(np.float64)
        r = np.linalg.norm(pts, axis=1)
        cloud, tree = small_gicp.preprocess_points(pts[(r >= lo) & (r <= hi)], 0.03, 10, 2)
        return (cloud, tree), cloud.size()

    def register(cloud, previous, guess):
        res = small_gicp.align(previous[0], cloud[0], previous[1], guess, registration_type="GICP",
                               max_correspondence_distance=cfg.icp.max_correspondence_m, num_threads=2)
        return np.asarray(res.T_target_source).copy() if res.num_inliers >= 10 else None

    return chained(frames, prepare, register)


def _open(spec: dict):
    from tofmap.read.recording import open_recording

    rec = open_recording(spec["rec"])
    if spec.get("resize"):
        from tofmap.read.tum_rgbd import TumDepthFrames

        rec.frames = TumDepthFrames(spec["rec"], resize_to=tuple(spec["resize"]))
    return rec


def run_one(spec: dict) -> None:
    """One benchmark cell, in this process (called as ``_run SPEC``)."""
    started = time.perf_counter()
    out = Path(spec["out"])
    kind = spec["kind"]
    from tofmap.registration.methods import RegistrationConfig

    if kind == "tofmap":  # what `tofmap register [--global]` runs
        from tofmap.config import RunConfig
        from tofmap.pipeline import register
        from tofmap.mapping.build import MapConfig

        rec = _open(spec)
        cfg = RegistrationConfig(method=int(spec["method"]), aligner=spec.get("aligner", ALIGNER))
        cfg.frames.source_seed = int(spec.get("seed", 0))
        config = RunConfig(registration=cfg, map=MapConfig(mesh="none"), global_graph=bool(spec.get("graph")))
        register(rec, config, nav_folder=out, started=started).write(out)
    elif kind == "kiss":
        from tofmap.registration.kiss import kiss_odometry

        rec = _open(spec)
        lo, hi = RegistrationConfig().frames.min_range_m, RegistrationConfig().frames.max_range_m
        poses = kiss_odometry(rec.frames, max_range=hi, min_range=lo)
        _write_summary(out, rec, "kiss-icp", rec.frames.timestamps, poses, started)
    elif kind == "gtmap":
        from tofmap.demo import camera_trajectory
        from tofmap.export import write_point_cloud
        from tofmap.frames.prepare import prepare_frame
        from tofmap.mapping.voxel_map import VoxelMap
        from tofmap.mapping.build import tsdf_for
        from tofmap.mapping.build import MapConfig

        rec = _open(spec)
        traj, idx = camera_trajectory(rec)
        cfg, map_cfg = RegistrationConfig(), MapConfig(map=spec.get("map", "tsdf"))
        tsdf = tsdf_for(rec, cfg.frames, map_cfg) if map_cfg.map == "tsdf" else None
        vmap = VoxelMap(map_cfg.voxel_m)
        for i, T in zip(idx, traj.matrices()):
            p = prepare_frame(rec.frames[int(i)], cfg.frames)
            if tsdf is not None:
                tsdf.integrate(p.xyz, T)
            else:
                vmap.integrate(p.points @ T[:3, :3].T + T[:3, 3])
        out.mkdir(parents=True, exist_ok=True)
        write_point_cloud(out / "map.ply", tsdf.point_cloud() if tsdf is not None else vmap.to_open3d())
        _write_summary(out, rec, "ground truth", traj.t, traj.matrices(), started)
    elif kind == "open3d":
        rec = _open(spec)
        times, poses, failed = open3d_frame_to_frame(rec.frames, RegistrationConfig())
        _write_summary(out, rec, "open3d f2f", times, poses, started, {"icp_failed": failed})
    elif kind == "small_gicp":
        rec = _open(spec)
        times, poses, failed = small_gicp_frame_to_frame(rec.frames, RegistrationConfig())
        _write_summary(out, rec, "small_gicp f2f", times, poses, started, {"icp_failed": failed})
    else:
        raise ValueError(kind)


# ------------------------------------------------------------------------ recordings
def _simulate(name: str, work: Path, quick: bool) -> Path:
    from tofmap.sim import simulate

    if REUSE and (work / name / "recording.toml").exists():
        return work / name
    kw = {"frames": QUICK_FRAMES[name], "still_s": 4.0} if quick else {}
    return simulate(name, work / name, seed=SEEDS[name], **kw)


def _simulate_memory_workspace(work: Path, frames: int, still_s: float) -> Path:
    """A memory-test recording: the workspace (same seed), ``frames`` frames after a
    ``still_s`` still period."""
    from tofmap.sim import simulate

    out = work / f"memory_workspace_{frames}"
    if REUSE and (out / "recording.toml").exists():
        return out
    return simulate("workspace", out, seed=SEEDS["workspace"], frames=frames, still_s=still_s)


def _replay(name: str, source: Path, work: Path, quick: bool) -> Path:
    """A hybrid recording of the real flight ``source`` (``tofmap.sim.replay.replay``) with
    the camera-noise seed ``HYBRID_SEEDS[name]``; --quick: its first ``HYBRID_QUICK_FRAMES``."""
    from tofmap.sim.replay import replay

    out = work / name.replace(" ", "_")
    if REUSE and (out / "recording.toml").exists():
        return out
    return replay(source, out, seed=HYBRID_SEEDS[name], frames=HYBRID_QUICK_FRAMES if quick else None)


def _tum_subset(src: Path, dst: Path, n: int) -> Path:
    """A TUM folder with the first n depth images (copies: tofmap reads no file listed in
    depth.txt that resolves outside the folder), for --quick."""
    if REUSE and (dst / "depth.txt").exists():
        return dst
    (dst / "depth").mkdir(parents=True)
    lines = [ln for ln in (src / "depth.txt").read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    (dst / "depth.txt").write_text("\n".join(lines[:n]) + "\n")
    for line in lines[:n]:
        shutil.copy(src / line.split()[1], dst / line.split()[1])
    for name in ("groundtruth.txt", "accelerometer.txt", "recording.toml"):
        if (src / name).exists():
            os.symlink((src / name).resolve(), dst / name)
    return dst


# ------------------------------------------------------------------------ evaluation
def evaluate(out: Path, rec) -> dict:
    """ATE, drift, end-point error and end yaw error of OUT/trajectory.tum against the
    recording ``rec``'s ground truth, and the accuracy of OUT/map.ply against its
    scene.ply where both are there: ``evaluate_against_recording``, as ``tofmap evaluate
    OUT`` does (the recording's known clock offset; writes OUT/evaluation.json)."""
    from tofmap.evaluation.run import evaluate_against_recording

    ev = evaluate_against_recording(out, rec, scene="auto" if (out / "map.ply").exists() else None, plot=False)
    flag = {"se3": "", "translation": "†", "first": "‡"}[ev["ate"]["alignment"]["method"]]
    return {"ate": ev["ate_rmse_m"], "ate_flag": flag, "drift": ev["drift_percent"],
            "end_m": ev["drift"]["end_error_m"], "yaw": ev["drift"]["end_yaw_error_deg"], "map": ev.get("map"),
            "T_align": np.asarray(ev["drift"]["T_gt_est"])}


def graph_stats(out: Path, summary: dict) -> dict:
    """The graph stage of a ``--global`` cell: keyframes, loop candidates accepted and
    rejected (by ICP verification, by the optimiser) from OUT/loops.json, and its time
    (pose graph + re-mapping at the corrected poses, s) against the run's wall time."""
    doc = json.loads((out / "loops.json").read_text())
    loops = doc["loops"]
    t = summary["timings_s"]
    remap_s = t.get("re-mapping", 0.0) + t.get("mapping", 0.0)   # "mapping": the map built once, after the graph
    graph_s = t.get("pose_graph", 0.0) + remap_s
    return {"keyframes": len(doc["keyframes"]), "candidates": len(loops),
            "accepted": sum(lp["accepted"] for lp in loops),
            "rejected_icp": sum(not lp["verified"] for lp in loops),
            "rejected_optimiser": sum(lp["verified"] and not lp["kept_by_optimiser"] for lp in loops),
            "graph_s": graph_s, "remap_s": remap_s, "wall_s": summary["wall_time_s"],
            "share": graph_s / summary["wall_time_s"]}


def _wall_masks(p: np.ndarray, band: float = 0.25) -> dict[str, tuple[np.ndarray, int]]:
    """Map points within ``band`` (m) of each room wall, away from corners, floor,
    ceiling and the furniture / door / picture against that wall (tofmap/sim/scenes.py).
    The band (25 cm) must hold the map's wall wherever the registration put it: a wall
    drawn twice, 12 cm apart, by the start and the end of the workspace's turn is not a
    single plane, and a ±10 cm band would see only one copy, or none."""
    x, y, z = p.T
    (x0, x1), (y0, y1), _ = ROOM["x"], ROOM["y"], ROOM["z"]
    zs = (z > 0.15) & (z < 2.55)
    inner_y = (y > y0 + 0.2) & (y < y1 - 0.2)
    inner_x = (x > x0 + 0.2) & (x < x1 - 0.2)
    door = (y > -1.8) & (y < -0.5) & (z < 2.3)
    shelf = (y > -1.0) & (y < 0.4) & (z < 2.1)
    counter = (x > -2.6) & (x < 0.6) & ((z < 1.0) | ((z > 1.4) & (z < 2.3)))
    cabinet = (x > 1.7) & (x < 2.7) & (z < 1.3)
    picture = (x > -0.1) & (x < 1.1) & (z > 1.1) & (z < 2.0)
    chair = (x > -2.1) & (x < -1.5) & (z < 0.95)   # the chair whose backrest stands 7 cm from the +y wall
    return {
        "x=-3": ((np.abs(x - x0) < band) & inner_y & zs & ~door, 0),
        "x=+3": ((np.abs(x - x1) < band) & inner_y & zs & ~shelf, 0),
        "y=-2.5": ((np.abs(y - y0) < band) & inner_x & zs & ~counter & ~cabinet, 1),
        "y=+2.5": ((np.abs(y - y1) < band) & inner_x & zs & ~picture & ~chair, 1),
    }


def wall_planarity(map_ply: Path, T_align: np.ndarray) -> dict[str, float]:
    """RMS residual (m) of a least-squares plane through the map points near each wall,
    the map put into the scene frame by the first-pose alignment."""
    import open3d as o3d

    pts = np.asarray(o3d.io.read_point_cloud(str(map_ply)).points)
    pts = pts @ T_align[:3, :3].T + T_align[:3, 3]
    out = {}
    for name, (mask, _) in _wall_masks(pts).items():
        q = pts[mask]
        if len(q) < 100:
            out[name] = float("nan")
            continue
        c = q - q.mean(axis=0)
        normal = np.linalg.svd(c, full_matrices=False)[2][2]
        out[name] = float(np.sqrt(np.mean((c @ normal) ** 2)))
    return out


# ---------------------------------------------------------------------------- driver
def host_cpu_line() -> str | None:
    """The aggregate ``cpu`` line of /proc/stat (Linux), None elsewhere."""
    try:
        with open("/proc/stat") as f:
            return f.readline()
    except OSError:
        return None


def steal_percent(before: str | None, after: str | None) -> float | None:
    """% of the CPU time between two /proc/stat ``cpu`` lines that the host gave to other
    guests (steal: user, nice, system, idle, iowait, irq, softirq, steal are the time;
    guest time is inside user). None where either line is missing or no time passed."""
    if not before or not after:
        return None
    a, b = ([int(v) for v in line.split()[1:9]] for line in (before, after))
    total = sum(b) - sum(a)
    return 100.0 * (b[7] - a[7]) / total if total > 0 else None


def _run_cell(spec: dict) -> dict:
    spec_json = json.dumps(spec)
    before = host_cpu_line()
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "_run", spec_json], capture_output=True,
                          text=True, timeout=RUN_TIMEOUT_S, env={**os.environ, "PYTHONWARNINGS": "ignore"})
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["?"]
        return {"error": tail[0][:160]}
    summary = json.loads((Path(spec["out"]) / "summary.json").read_text())
    summary["host_steal_percent"] = steal_percent(before, host_cpu_line())
    return summary


def _fmt(v, spec: str, dash: str = "–") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return dash
    return format(v, spec)


def benchmark(recs: list[dict], work: Path, log=print) -> list[dict]:
    rows = []
    from tofmap.evaluation.run import ground_truth_file
    from tofmap.read.recording import open_recording

    for r in recs:
        rec = open_recording(r["path"]) if r.get("evaluate", True) else None
        if rec is not None and ground_truth_file(rec) is None:
            log(f"  {r['name']}: no ground truth, not evaluated")
            rec = None
        for label, spec in r["cells"]:
            if isinstance(spec, str):  # not available
                rows.append({"recording": r["name"], "method": label, "note": spec})
                log(f"  {r['name']:<18} {label:<16} {spec}")
                continue
            out = work / "out" / f"{r['name']}_{label}".replace(" ", "_")
            spec = {**spec, "rec": str(r["path"]), "out": str(out)}
            if spec["kind"] == "tofmap":
                spec.setdefault("aligner", ALIGNER)
            if r.get("resize"):
                spec["resize"] = r["resize"]
            t0 = time.perf_counter()
            if REUSE and (out / "summary.json").exists():  # an earlier run's cell, evaluated again
                s = json.loads((out / "summary.json").read_text())
            else:
                s = _run_cell(spec)
            row = {"recording": r["name"], "method": label, "size": r["size"], "wall_s": time.perf_counter() - t0}
            if "error" in s:
                row["note"] = "failed: " + s["error"]
            else:
                row.update(frames=s["frames"], fps=s["frames_per_second"], rss=s["peak_rss_mb"], note="",
                           steal=s.get("host_steal_percent"), run_s=s.get("wall_time_s"))
                if rec is not None:
                    ev = evaluate(out, rec)
                    row.update({k: ev[k] for k in ("ate", "ate_flag", "drift", "end_m", "yaw", "map")})
                    if r.get("walls") and (out / "map.ply").exists():
                        walls = wall_planarity(out / "map.ply", ev["T_align"])
                        row["walls"] = walls
                        row["walls_max"] = float(np.nanmax(list(walls.values())))
                if spec.get("graph"):
                    row["graph"] = graph_stats(out, s)
                    g = row["graph"]
                    row["note"] = (f"{g['keyframes']} keyframes, loops {g['accepted']}/{g['candidates']} accepted "
                                   f"({g['rejected_icp']} rejected by ICP, {g['rejected_optimiser']} by the "
                                   f"optimiser)")
                if label.startswith("GT poses"):
                    row["note"] = ("reference: map from the true poses, same preprocessing and "
                                   + ("voxel map" if spec.get("map") == "voxel" else "TSDF map"))
                if s.get("icp_failed"):
                    row["note"] = f"ICP failed on {s['icp_failed']} frames"
                if isinstance(s.get("sources"), dict) and s.get("icp_rejected"):
                    row["note"] = "; ".join(filter(None, [row["note"], f"{s['icp_rejected']} ICP results rejected"]))
            rows.append(row)
            log(f"  {r['name']:<18} {label:<16} ATE {_fmt(row.get('ate'), '.4f')}{row.get('ate_flag', '')} m  "
                f"drift {_fmt(row.get('drift'), '.2f')} %  {_fmt(row.get('fps'), '.1f')} frames/s  "
                f"steal {_fmt(row.get('steal'), '.0f')} %  {_fmt(row.get('rss'), '.0f')} MB  ({row['wall_s']:.0f} s) "
                f"{row.get('note', '')}")
    return rows


COLUMNS = ["recording", "size", "method", "frames", "ATE RMSE m", "drift %", "end err m", "end yaw err °",
           "walls cm (max)", "map acc. cm mean/p90", "complete % 2/5 cm", "frames/s", "host steal %",
           "graph % of time", "peak MB", "note"]


def table_rows(rows: list[dict]) -> list[list[str]]:
    out = []
    for r in rows:
        m = r.get("map") or {}  # map.ply against scene.ply (tofmap.evaluation.map_accuracy)
        acc = f"{100 * m['accuracy_mean_m']:.1f} / {100 * m['accuracy_p90_m']:.1f}" if m else "–"
        complete = f"{100 * m['completeness_2cm']:.0f} / {100 * m['completeness_5cm']:.0f}" if m else "–"
        out.append([r["recording"], r.get("size", ""), r["method"], _fmt(r.get("frames"), "d", ""),
                    _fmt(r.get("ate"), ".4f", "") + r.get("ate_flag", ""), _fmt(r.get("drift"), ".2f"),
                    _fmt(r.get("end_m"), ".3f"), _fmt(r.get("yaw"), ".2f"),
                    _fmt(100 * r["walls_max"] if "walls_max" in r else None, ".1f"), acc, complete,
                    _fmt(r.get("fps"), ".1f", ""), _fmt(r.get("steal"), ".0f"),
                    _fmt(100 * r["graph"]["share"] if "graph" in r else None, ".0f"),
                    _fmt(r.get("rss"), ".0f", ""), r.get("note", "")])
    return out


def format_table(rows: list[dict], markdown: bool) -> str:
    body = table_rows(rows)
    if markdown:
        lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
        lines += ["| " + " | ".join(c.replace("|", "/") for c in row) + " |" for row in body]
        return "\n".join(lines)
    widths = [max(len(COLUMNS[i]), *(len(row[i]) for row in body)) for i in range(len(COLUMNS))]
    fmt = lambda row: "  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip()  # noqa: E731
    return "\n".join([fmt(COLUMNS), fmt(["-" * w for w in widths])] + [fmt(row) for row in body])


def _get(rows, rec, method):
    return next((r for r in rows if r["recording"] == rec and r["method"] == method), None)


def verdict(ok: bool | None) -> str:
    """A target's verdict: met, NOT met, or n/a (no result)."""
    return "n/a" if ok is None else ("met" if ok else "NOT met")


def targets(rows: list[dict], recs: list[dict]) -> list[str]:
    """'met' / 'NOT met' lines for the stated targets."""
    lines = []

    names = {r["name"] for r in recs}
    if "hallway" in names:
        r = _get(rows, "hallway", "method 4")
        d = r.get("drift") if r else None
        lines.append(f"hallway method 4 drift < 1 % (no manual step): {_fmt(d, '.2f')} % -> "
                     f"{verdict(None if d is None else d < 1.0)}")
    if "workspace" in names:
        r = _get(rows, "workspace", "method 4") or {}
        y = r.get("yaw")
        lines.append(f"workspace method 4 yaw error after the full turn < 1°: {_fmt(y, '.2f')}° -> "
                     f"{verdict(None if y is None else y < 1.0)}")
        others = ", ".join(f"{x['method']} {_fmt(x.get('yaw'), '.2f')}°" for x in rows
                           if x["recording"] == "workspace" and x["method"] != "method 4")
        lines.append(f"    (others: {others})")
        w = r.get("walls")
        if w:
            lines.append("workspace method 4 walls single planes, plane-fit RMS < 2 cm: "
                         + ", ".join(f"{k} {100 * v:.1f} cm" for k, v in w.items())
                         + f" -> {verdict(bool(np.all(np.isfinite(list(w.values())))) and bool(max(w.values()) < 0.02))}")
    for rec in [r for r in recs if r["name"].startswith("tum")]:
        base = [x for x in rows if x["recording"] == rec["name"] and x["method"] in BASELINE_CELLS
                and x.get("ate") is not None]
        for label in ("method 4", "method 3"):
            m = _get(rows, rec["name"], label)
            if not m or m.get("ate") is None:
                lines.append(f"{rec['name']}: {label} has no result -> n/a")
                continue
            below = len(base) >= 2 and all(m["ate"] < b["ate"] for b in base)  # KISS-ICP and open3d f2f at least
            seeds = [x["ate"] for x in rows if x["recording"] == rec["name"] and x.get("ate") is not None
                     and x["method"].startswith(label + ", seed")]
            spread = (f"; over the source subsample's seeds 0, {', '.join(map(str, SEED_SPREAD))}: mean "
                      f"{100 * np.mean([m['ate'], *seeds]):.2f} cm, {100 * min(m['ate'], *seeds):.2f}–"
                      f"{100 * max(m['ate'], *seeds):.2f}") if seeds else ""
            lines.append(f"{rec['name']}: {label} ATE {m['ate'] * 100:.2f} cm below every baseline ("
                         + ", ".join(f"{b['method']} {b['ate'] * 100:.2f} cm" for b in base)
                         + f") and < 2.5 cm -> {verdict(below and m['ate'] < 0.025)}{spread}")
    # issue 4's methods 1-4; the pose graph (issue 7) has its own cost target
    small = [x for x in rows if x.get("size") == "224×171" and x["method"].startswith("method") and "fps" in x
             and x["method"] != GRAPH and not x["recording"].startswith("memory")]
    if small:
        slow = [f"{x['recording']} {x['method']} {x['fps']:.1f}"
                + (f" (steal {x['steal']:.0f} %)" if x.get("steal") is not None else "") for x in small if x["fps"] < 20]
        steal = [x["steal"] for x in small if x.get("steal") is not None]
        lines.append(f"≥ 20 frames/s end to end for 224×171 frames (methods 1-4, {len(small)} cells): "
                     f"min {min(x['fps'] for x in small):.1f} -> {verdict(not slow)}"
                     + (f"; below: {', '.join(slow)}" if slow else "")
                     + (f"; the host took {max(steal):.0f} % of the CPU time at most in these cells (steal)"
                        if steal else ""))
    for rec in recs:
        if rec.get("evaluate") is False:
            continue
        main = _get(rows, rec["name"], "method 4")
        if not main or "fps" not in main:  # no navigation (TUM): method 3
            main = _get(rows, rec["name"], "method 3")
        kiss = _get(rows, rec["name"], "KISS-ICP")
        if not main or not kiss or "fps" not in main or "fps" not in kiss or main.get("ate") is None \
                or kiss.get("ate") is None:
            continue
        ok = main["fps"] >= 2 * kiss["fps"] and main["ate"] <= kiss["ate"]
        lines.append(f"{rec['name']}: {main['method']} ≥ 2× KISS-ICP's frames/s at equal or better ATE: "
                     f"{main['fps']:.1f} vs {kiss['fps']:.1f} frames/s ({main['fps'] / kiss['fps']:.1f}×), ATE "
                     f"{main['ate']:.4f} vs {kiss['ate']:.4f} m -> {verdict(ok)}")
    mem = sorted((x for x in rows if x["recording"].startswith("memory") and "rss" in x), key=lambda x: x["frames"])
    if len(mem) == 2:
        a, b = mem
        ok = b["rss"] <= 1.10 * a["rss"]
        lines.append(f"peak memory flat in recording length (method 4, workspace {a['frames']} vs "
                     f"{b['frames']} frames, same room and end): {a['rss']:.0f} vs {b['rss']:.0f} MB "
                     f"({b['rss'] / a['rss']:.2f}×; flat = within 10 %) -> {verdict(ok)}")
    return lines


GRAPH = "method 4 + graph"
GRAPH_CELL = (GRAPH, {"kind": "tofmap", "method": 4, "graph": True})
#: the baseline cells' labels (``_cells``)
BASELINE_CELLS = ("KISS-ICP", "open3d f2f", "small_gicp f2f")


def issue25_targets(rows: list[dict], recs: list[dict]) -> list[str]:
    """Issue 25's targets (the aligner's speed and accuracy) from this run: method 4's
    frames/s end to end ≥ 100 on the simulated workspace, hallway and flight and ≥ 60 on
    TUM fr1_xyz at 640 × 480, ≥ 5× KISS-ICP's; TUM's methods 3 and 4 below every baseline
    cell (small_gicp's included), < 1.5 cm aimed at; the hallway's method 4 drift < 0.5 %;
    the memory test's peaks below 780 MB; and, with ``--reference``, each recording's
    methods 3 and 4 with the one aligner against the other."""
    lines = []
    for name, floor in (("workspace", 100), ("hallway", 100), ("flight", 100), ("tum fr1_xyz", 60)):
        m, kiss = _get(rows, name, "method 4"), _get(rows, name, "KISS-ICP")
        if not m or "fps" not in m:
            continue
        lines.append(f"[25] {name} method 4 ≥ {floor} frames/s end to end: {m['fps']:.1f} -> {verdict(m['fps'] >= floor)}")
        if kiss and "fps" in kiss:
            lines.append(f"[25] {name} method 4 ≥ 5× KISS-ICP's frames/s: {m['fps']:.1f} vs {kiss['fps']:.1f} "
                         f"({m['fps'] / kiss['fps']:.1f}×) -> {verdict(m['fps'] >= 5 * kiss['fps'])}")
    for rec in [r for r in recs if r["name"].startswith("tum")]:
        base = [x for x in rows if x["recording"] == rec["name"] and x["method"] in BASELINE_CELLS
                and x.get("ate") is not None]
        for label in ("method 3", "method 4"):
            m = _get(rows, rec["name"], label)
            if not m or m.get("ate") is None or len(base) < len(BASELINE_CELLS):
                continue
            best = min(base, key=lambda b: b["ate"])
            lines.append(f"[25] {rec['name']} {label} ATE below every baseline: {100 * m['ate']:.2f} cm vs "
                         f"{best['method']} {100 * best['ate']:.2f} cm (the best of them) -> "
                         f"{verdict(m['ate'] < best['ate'])}; < 1.5 cm -> {verdict(m['ate'] < 0.015)}")
    h = _get(rows, "hallway", "method 4")
    if h and h.get("drift") is not None:
        lines.append(f"[25] hallway method 4 drift < 0.5 % without the graph: {h['drift']:.2f} % -> "
                     f"{verdict(h['drift'] < 0.5)}")
    mem = [x for x in rows if x["recording"].startswith("memory") and "rss" in x]
    if mem:
        lines.append("[25] peak memory below 780 MB: " + ", ".join(f"{x['recording']} {x['rss']:.0f} MB" for x in mem)
                     + f" -> {verdict(all(x['rss'] < 780 for x in mem))}")
    for rec in recs:
        for label in ("method 3", "method 4"):
            ref = next((x for x in rows if x["recording"] == rec["name"] and x["method"].startswith(label + " ")
                        and x["method"] != GRAPH and "fps" in x), None)
            m = _get(rows, rec["name"], label)
            if ref is None or not m or "fps" not in m:
                continue
            lines.append(f"    {rec['name']} {label}: {ALIGNER} ATE {_fmt(None if m.get('ate') is None else 100 * m['ate'], '.2f')}"
                         f" cm at {m['fps']:.1f} frames/s; {ref['method'][len(label) + 1:]} "
                         f"{_fmt(None if ref.get('ate') is None else 100 * ref['ate'], '.2f')} cm at {ref['fps']:.1f}")
    return lines


def graph_targets(rows: list[dict], recs: list[dict]) -> list[str]:
    """'met' / 'NOT met' lines for issue 7's targets (the pose graph, method 4 + graph)."""
    lines = []

    names = {r["name"] for r in recs}
    g = lambda rec: _get(rows, rec, GRAPH) or {}  # noqa: E731
    if "workspace" in names:
        y = g("workspace").get("yaw")
        lines.append(f"[7] workspace {GRAPH} yaw error after the full turn < 0.3°: {_fmt(y, '.2f')}° -> "
                     f"{verdict(None if y is None else y < 0.3)}")
    if "hallway" in names:
        r = g("hallway")
        d = r.get("drift")
        lines.append(f"[7] hallway {GRAPH} end-point drift < 0.3 % of the path: {_fmt(d, '.2f')} % -> "
                     f"{verdict(None if d is None else d < 0.3)}")
        gs, base = r.get("graph"), (_get(rows, "hallway", "method 4") or {}).get("run_s")
        if gs and base:
            added = (gs["wall_s"] - base) / base
            lines.append(f"[7] hallway ({r['frames']} frames): {GRAPH} ({gs['wall_s']:.1f} s; pose graph "
                         f"{gs['graph_s'] - gs['remap_s']:.1f} s, then the map at the corrected poses "
                         f"{gs['remap_s']:.1f} s) adds < 30 % to method 4's run ({base:.1f} s, same run): "
                         f"{100 * added:.0f} % -> {verdict(added < 0.30)}")
    if "flight" in names:
        a, b = (_get(rows, "flight", "method 4") or {}).get("ate"), g("flight").get("ate")
        below = None if a is None or b is None or a <= 0 else 1.0 - b / a
        lines.append(f"[7] flight {GRAPH} ATE ≥ 30 % below method 4: {_fmt(b, '.4f')} vs {_fmt(a, '.4f')} m ("
                     f"{_fmt(None if below is None else 100 * below, '.0f')} % below) -> "
                     f"{verdict(None if below is None else below >= 0.30)}")
    for rec in [r for r in recs if r["name"].startswith("tum")]:
        a = g(rec["name"]).get("ate")
        lines.append(f"[7] {rec['name']}: {GRAPH} ATE < 1.5 cm: {_fmt(None if a is None else 100 * a, '.2f')} cm -> "
                     f"{verdict(None if a is None else a < 0.015)}")
    if "door-loop" in names:
        r = g("door-loop")
        e, closed = r.get("end_m"), (r.get("graph") or {}).get("accepted", 0)
        lines.append(f"[7] door-loop {GRAPH}: the loop closes ({closed} closures accepted), end-point error < 5 cm: "
                     f"{_fmt(None if e is None else 100 * e, '.1f')} cm -> "
                     f"{verdict(None if e is None else closed > 0 and e < 0.05)}")
    return lines


def _seed_ates(rows: list[dict], rec: str, label: str) -> list[float]:
    """ATE of ``label``'s cells on ``rec`` over the source subsample's seeds: the default
    cell (seed 0) and the ``SEED_SPREAD`` cells there are (TUM)."""
    return [x["ate"] for x in rows if x["recording"] == rec and x.get("ate") is not None
            and (x["method"] == label or x["method"].startswith(label + ", seed"))]


def issue24_targets(rows: list[dict], recs: list[dict]) -> list[str]:
    """'met' / 'NOT met' lines for issue 24's targets, from the same run's cells: on every
    row method 4's ATE ≤ the best of methods 1 and 3 (TUM, without method 1: method 3;
    a difference within the seed spread counts as a tie, met); ≤ 0.7 × that on the
    simulations and the hybrid rows; the hybrid rows' ATE < 3 cm and drift < 1 %; the
    demo's ATE < 2 cm; TUM's method 4 within 3 % of method 3 or better; and
    method 4 + graph ≤ method 4 wherever both ran."""
    lines = []

    cm = lambda v, f=".2f": _fmt(None if v is None else 100 * v, f)  # noqa: E731
    ate = lambda rec, label: (_get(rows, rec, label) or {}).get("ate")  # noqa: E731
    judged = [r["name"] for r in recs if r.get("evaluate") is not False]
    hybrid = [n for n in judged if n.startswith("hybrid")]

    def refs(name):  # method 1 and method 3 where the row ran them (door-loop: neither)
        return {lab: ate(name, lab) for lab in ("method 1", "method 3") if _get(rows, name, lab)}

    def best(ref):
        return None if not ref or None in ref.values() else min(ref.values())

    for name in judged:
        ref = refs(name)
        if not ref:
            continue
        m4, b = ate(name, "method 4"), best(ref)
        ok = None if m4 is None or b is None else m4 <= b
        tie = ""
        s3, s4 = _seed_ates(rows, name, "method 3"), _seed_ates(rows, name, "method 4")
        if ok is False and name.startswith("tum") and len(s3) > 1 and len(s4) > 1:
            spread = max(max(s3) - min(s3), max(s4) - min(s4))
            ok = m4 - b <= spread
            tie = (f"; {cm(m4 - b)} cm above, the seed spread (seeds 0, {', '.join(map(str, SEED_SPREAD))}) "
                   f"{cm(spread)} cm: " + ("a tie" if ok else "beyond it"))
        label = "min(" + ", ".join(ref) + ")" if len(ref) > 1 else next(iter(ref))
        lines.append(f"[24] {name} method 4 ATE ≤ {label}: {cm(m4)} cm vs "
                     + ", ".join(f"{k} {cm(v)} cm" for k, v in ref.items()) + f"{tie} -> {verdict(ok)}")
    for name in [n for n in judged if n in SIMULATIONS or n in hybrid]:
        ref = refs(name)
        if len(ref) < 2:
            continue
        m4, b = ate(name, "method 4"), best(ref)
        share = None if m4 is None or not b else m4 / b
        lines.append(f"[24] {name} method 4 ATE ≤ 0.7 × min(method 1, method 3): {cm(m4)} vs 0.7 × {cm(b)} cm "
                     f"({_fmt(None if share is None else 100 * share, '.0f')} % of it) -> "
                     f"{verdict(None if share is None else m4 <= 0.7 * b)}")
    for name in hybrid:
        r = _get(rows, name, "method 4") or {}
        a, d = r.get("ate"), r.get("drift")
        lines.append(f"[24] {name} method 4 ATE < 3 cm and end-point drift < 1 % of the path: ATE {cm(a)} cm, "
                     f"drift {_fmt(d, '.2f')} % -> {verdict(None if a is None or d is None else a < 0.03 and d < 1.0)}")
    if "demo" in judged:
        a = ate("demo", "method 4")
        lines.append(f"[24] demo method 4 ATE < 2 cm: {cm(a)} cm -> {verdict(None if a is None else a < 0.02)}")
    for name in [n for n in judged if n.startswith("tum")]:
        a, b = ate(name, "method 4"), ate(name, "method 3")
        more = None if a is None or not b else a / b - 1.0
        lines.append(f"[24] {name} method 4 ATE within 3 % of method 3 or better: {cm(a)} vs {cm(b)} cm "
                     f"({_fmt(None if more is None else 100 * more, '+.1f')} %) -> "
                     f"{verdict(None if more is None else a <= 1.03 * b)}")
    for name in judged:
        if not _get(rows, name, "method 4") or not _get(rows, name, GRAPH):
            continue
        a, g = ate(name, "method 4"), ate(name, GRAPH)
        lines.append(f"[24] {name} {GRAPH} ATE ≤ method 4: {cm(g)} vs {cm(a)} cm -> "
                     f"{verdict(None if a is None or g is None else g <= a)}")
    return lines


def graph_comparison(rows: list[dict]) -> list[str]:
    """Per recording, method 4 without and with the graph: what deciding on ``--global``
    as the default needs (accuracy and the time it costs)."""
    lines = []
    for rec in dict.fromkeys(r["recording"] for r in rows):
        a, b = _get(rows, rec, "method 4"), _get(rows, rec, GRAPH)
        if not a or not b or "fps" not in a or "fps" not in b:
            continue
        pair = lambda k, f, scale=1.0: (f"{_fmt(None if a.get(k) is None else scale * a[k], f)} → "  # noqa: E731
                                        f"{_fmt(None if b.get(k) is None else scale * b[k], f)}")
        acc = lambda r: (r.get("map") or {}).get("accuracy_mean_m")  # noqa: E731
        gs = b.get("graph", {})
        lines.append(f"  {rec:<16} ATE {pair('ate', '.4f')} m, drift {pair('drift', '.2f')} %, end "
                     f"{pair('end_m', '.3f')} m, yaw {pair('yaw', '.2f')}°, map acc. "
                     f"{_fmt(None if acc(a) is None else 100 * acc(a), '.1f')} → "
                     f"{_fmt(None if acc(b) is None else 100 * acc(b), '.1f')} cm, frames/s {a['fps']:.1f} → "
                     f"{b['fps']:.1f}; loops {gs.get('accepted', 0)}/{gs.get('candidates', 0)}, graph "
                     f"{_fmt(gs.get('graph_s'), '.1f')} s = {_fmt(100 * gs['share'] if gs else None, '.0f')} % of "
                     f"the run")
    return lines


def _cells(with_nav: bool, tum: bool = False) -> list[tuple[str, object]]:
    cells: list[tuple[str, object]] = []
    if with_nav:
        cells += [(f"method {m}", {"kind": "tofmap", "method": m}) for m in (1, 2, 3, 4)] + [GRAPH_CELL]
    else:
        cells += [("method 3", {"kind": "tofmap", "method": 3})]
        if tum:  # an accelerometer: method 4 with its tilt as the prior (the graph: ICP edges only)
            cells += [("method 4", {"kind": "tofmap", "method": 4}), GRAPH_CELL]
            # TUM's ATE target lies within what ICP's source subsample makes of it: the spread
            cells += [(f"method {m}, seed {seed}", {"kind": "tofmap", "method": m, "seed": seed})
                      for m in (3, 4) for seed in SEED_SPREAD]
    if REFERENCE:  # the other aligner, methods 3 and 4
        other = next(a for a in ("small-gicp", "open3d") if a != ALIGNER)
        cells += [(f"method {m} {other}", {"kind": "tofmap", "method": m, "aligner": other}) for m in (3, 4)]
    if BASELINES:
        cells += [("KISS-ICP", {"kind": "kiss"}), ("open3d f2f", {"kind": "open3d"}),
                  ("small_gicp f2f", {"kind": "small_gicp"})]
    return cells


def _has_body_nav(path: Path) -> bool:
    from tofmap.read.recording import open_recording

    rec = open_recording(path)
    nav = rec.navdata
    return nav is not None and nav.axes == "body" and all(c in nav.table for c in ("gx", "gy", "gz"))


def _selected(only: list[str] | None, name: str) -> bool:
    """Whether the default set's row ``name`` is in --only's selection: a row's name, or the
    first word(s) of several (``hybrid``: both hybrid rows; ``tum``: both TUM sizes)."""
    return not only or any(name == o or name.startswith(o + " ") for o in only)


def build_set(args, work: Path, log=print) -> list[dict]:
    recs = []
    if args.recs:
        for p in args.recs:
            p = Path(p).resolve()
            nav = _has_body_nav(p)
            recs.append({"name": p.name, "path": p, "size": "", "cells": _cells(nav, tum=not nav)})
        return recs
    only = getattr(args, "only", None)
    keep = lambda name: _selected(only, name)  # noqa: E731
    t0 = time.perf_counter()
    paths = {}
    for name in [n for n in SEEDS if keep(n)]:
        paths[name] = _simulate(name, work, args.quick)
        log(f"simulated {name} (seed {SEEDS[name]}) -> {paths[name]}")
    if paths:
        log(f"simulation took {time.perf_counter() - t0:.0f} s")
    for name in [n for n in SIMULATIONS if n in paths]:
        cells = _cells(True)
        if name == "workspace":  # the planarity a map from the true poses has (same preprocessing, map)
            cells += [("GT poses", {"kind": "gtmap"}), ("GT poses voxel", {"kind": "gtmap", "map": "voxel"})]
        recs.append({"name": name, "path": paths[name], "size": "224×171", "cells": cells,
                     "walls": name == "workspace"})
    if "door-loop" in paths:
        recs.append({"name": "door-loop", "path": paths["door-loop"], "size": "224×171",
                     "cells": [("method 4", {"kind": "tofmap", "method": 4}), GRAPH_CELL]})
    hybrids = [n for n in HYBRID_SEEDS if keep(n)]
    source = Path(getattr(args, "hybrid_source", HYBRID_DEFAULT))
    if hybrids and source.is_file():
        for name in hybrids:
            t0 = time.perf_counter()
            path = _replay(name, source, work, args.quick)
            log(f"replayed {source.name} as {name} (seed {HYBRID_SEEDS[name]}"
                + (f", {HYBRID_QUICK_FRAMES} frames" if args.quick else "") + f") -> {path} "
                f"({time.perf_counter() - t0:.0f} s)")
            recs.append({"name": name, "path": path, "size": "224×171", "cells": _cells(True)})
    elif hybrids:
        log(f"skipped the hybrid flight: {source} not found (the AR.Drone export getExpData7_24_8.mat)")
    if keep("demo"):
        if (DEMO / "recording.toml").exists():
            recs.append({"name": "demo", "path": DEMO, "size": "224×171", "cells": _cells(True)})
        else:
            log(f"skipped the demo: {DEMO} not found")
    tum = Path(args.tum)
    sizes = [(n, kw) for n, kw in (("tum fr1_xyz", {"size": "640×480"}),
                                   ("tum fr1_xyz 224", {"size": "224×171", "resize": list(TUM_SIZE)})) if keep(n)]
    if sizes and (tum / "depth.txt").exists():
        if args.quick:
            tum = _tum_subset(tum, work / "tum_subset", 60)
        for name, kw in sizes:
            recs.append({"name": name, "path": tum, **kw, "cells": _cells(False, tum=True)})
    elif sizes:
        log(f"skipped TUM: {tum} not found (expected depth.txt there)")
    for frames, still in MEMORY[args.quick]:
        if not keep(f"memory {frames}"):
            continue
        path = _simulate_memory_workspace(work, frames, still)
        log(f"simulated the memory test's {frames}-frame workspace ({still:g} s still) -> {path}")
        recs.append({"name": f"memory {frames}", "path": path, "size": "224×171", "evaluate": False,
                     "cells": [("method 4", {"kind": "tofmap", "method": 4})]})
    return recs


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_run"]:
        run_one(json.loads(argv[1]))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recs", nargs="*", help="recordings to use instead of the default set")
    ap.add_argument("--quick", action="store_true", help="reduced set (60-frame recordings) for smoke testing")
    ap.add_argument("--markdown", action="store_true", help="print the table as Markdown")
    ap.add_argument("--work", type=Path, default=None, help="keep recordings and outputs here (default: temp)")
    ap.add_argument("--tum", default=str(TUM_DEFAULT), help="TUM RGB-D folder (default: %(default)s)")
    ap.add_argument("--hybrid-source", default=str(HYBRID_DEFAULT),
                    help="the real flight the hybrid rows replay (default: %(default)s)")
    ap.add_argument("--only", action="append", default=None, metavar="ROW",
                    help="run only these rows of the default set (repeatable; a row's name, or its first word(s): "
                         "hybrid, tum, memory)")
    ap.add_argument("--no-baselines", action="store_true",
                    help="leave out the KISS-ICP and frame-to-frame cells (tofmap's own cells only)")
    ap.add_argument("--aligner", choices=("small-gicp", "open3d"), default="open3d",
                    help="the aligner of tofmap's cells (default: %(default)s)")
    ap.add_argument("--reference", action="store_true",
                    help="add cells of methods 3 and 4 with the other aligner")
    ap.add_argument("--reuse", action="store_true",
                    help="with --work: take the recordings and cells an earlier run left there and only evaluate "
                         "them again (for changed metrics); frames/s and memory are that run's")
    args = ap.parse_args(argv)
    if args.reuse and args.work is None:
        ap.error("--reuse needs --work (the folder an earlier run kept)")
    if args.only and args.recs:
        ap.error("--only selects rows of the default set; recordings named on the command line replace it")
    global REUSE, BASELINES, ALIGNER, REFERENCE
    REUSE, BASELINES, ALIGNER, REFERENCE = args.reuse, not args.no_baselines, args.aligner, args.reference
    started = time.perf_counter()
    print(f"tofmap registration benchmark ({'quick' if args.quick else 'full'}), seeds {SEEDS}, "
          f"hybrid seeds {HYBRID_SEEDS}, {os.cpu_count()} cores")
    tmp = None
    if args.work is None:
        tmp = tempfile.mkdtemp(prefix="tofmap-regbench-")
        work = Path(tmp)
    else:
        work = args.work
        work.mkdir(parents=True, exist_ok=True)
    try:
        recs = build_set(args, work)
        rows = benchmark(recs, work)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    print()
    print(format_table(rows, args.markdown))
    print()
    print("ATE: SE(3)-aligned († translation-only: the true camera stays at one point, where that is the SE(3) "
          "optimum; ‡ first-pose: the true positions lie on a line); drift: "
          "first-pose aligned, % of path; clocks: the recording's known offset (0 s).")
    for line in targets(rows, recs):
        print(line)
    print("\nissue 7, the pose graph (`register --global`; method 4 + graph):")
    for line in graph_targets(rows, recs):
        print(line)
    print("\nissue 24, method 4 against methods 1 and 3 and the graph against method 4, every row:")
    for line in issue24_targets(rows, recs):
        print(line)
    print(f"\nissue 25, speed and the aligner ({ALIGNER}; --reference: the other beside it):")
    for line in issue25_targets(rows, recs):
        print(line)
    print("\nmethod 4 → method 4 + graph, per recording (for deciding whether --global becomes the default):")
    for line in graph_comparison(rows):
        print(line)
    print(f"\nbenchmark wall time {time.perf_counter() - started:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
