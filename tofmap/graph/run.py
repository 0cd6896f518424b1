"""The pose graph on a registration run: ``optimise_run`` takes what
``register_recording`` returned (with the keyframes it kept, or the recording, whose
frames are then re-read for the keyframes), ``tofmap.mapping.build.rebuild_map`` re-reads and re-prepares
every frame and maps it at the corrected poses (the registration keeps only two
segments of frames in memory). ``tofmap.pipeline`` composes them into ``tofmap register``."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from tofmap.atomic import atomic_write_text
from tofmap.errors import TofmapError
from tofmap.graph.keyframes import KeyframeCollector, prepared_keyframes, select_keyframes
from tofmap.graph.optimise import GraphConfig, GraphResult, nav_noise_from, optimise_keyframes
from tofmap.graph.walls import wall_search_points
from tofmap.read.recording import Recording
from tofmap.registration.methods import RegistrationConfig, method_class
from tofmap.registration.pipeline import RegistrationRun

LOOPS_FILE = "loops.json"


def optimise_run(rec: Recording, run: RegistrationRun, cfg: GraphConfig | None = None,
                 reg_cfg: RegistrationConfig | None = None, progress: bool = False,
                 collected: KeyframeCollector | None = None) -> GraphResult:
    """Keyframes of ``run.trajectory``, their clouds as ``collected`` kept them during the
    registration (``keyframe_collector``) or else prepared from ``rec`` as the
    registration prepared them (``reg_cfg.frames``), odometry edges with ICP and (where
    ``run.nav`` covers both keyframes) navigation information, loop closures, the
    optimisation, and the corrected poses of every frame."""
    cfg = cfg or GraphConfig()
    reg_cfg = reg_cfg or RegistrationConfig()
    poses = run.trajectory.matrices()
    if rec.frames is None or len(rec.frames) != len(poses):
        raise TofmapError(f"the run has {len(poses)} poses but the recording "
                          f"{0 if rec.frames is None else len(rec.frames)} frames: not the run of this recording",
                          path=rec.path)
    t0 = time.perf_counter()
    picked = collected.picks() if collected is not None else np.zeros(0, dtype=int)
    keyframes = picked if len(picked) and picked[-1] == len(poses) - 1 else \
        select_keyframes(poses, cfg.keyframe_max_gap, cfg.keyframe_translation_m, cfg.keyframe_rotation_rad)
    vertical = vertical_known(run, reg_cfg)
    kept = {int(k): collected.get(int(k)) for k in keyframes} if collected is not None else {}
    missing = [int(k) for k in keyframes if kept.get(int(k)) is None]
    for prepared in prepared_keyframes(rec, missing, reg_cfg.frames, progress):
        kept[prepared.index] = (prepared.cloud, wall_search_points(prepared, cfg.walls.block_px))
    clouds = [kept[int(k)][0] for k in keyframes]
    wall_points = [kept[int(k)][1] for k in keyframes]
    t_clouds = time.perf_counter() - t0
    # navigation edges need positions: a tilt-only prior has none
    nav = run.nav if run.nav is not None and "position" in run.nav.known and run.nav_poses is not None else None
    nav_poses, covered = (run.nav_poses, run.nav_covered) if nav is not None else (None, None)
    noise = nav_noise_from(nav) if nav is not None else None
    result = optimise_keyframes(run.trajectory.t, poses, keyframes, clouds, cfg, nav_poses, covered, noise,
                                tuple(rec.camera.fov_deg), tuple(rec.camera.range_m),
                                wall_points=wall_points if vertical is True else None, progress=progress,
                                nav_scales=prior_scales(run.frames))
    result.timings_s = {"keyframe_clouds": t_clouds, **result.timings_s}
    if vertical is not True and cfg.walls.enabled:
        result.notes.append(f"wall directions: not searched ({vertical})")
    if noise is None:
        result.notes.append("no navigation: odometry edges carry ICP information only")
    else:
        result.notes.append(f"navigation noise from {noise.source}")
    return result


def prior_scales(frames) -> np.ndarray | None:
    """(N, 2) the scales (≥ 1) of the navigation prior's rotation and translation variance
    per frame, as the registration's prior check found them (frames.csv
    ``prior_scale_rotation``, ``prior_scale_translation``; 1 where a frame has none), or
    None where the run has no such columns."""
    columns = ["prior_scale_rotation", "prior_scale_translation"]
    if not all(c in frames for c in columns):
        return None
    return np.nan_to_num(frames[columns].to_numpy(dtype=float), nan=1.0)


def vertical_known(run: RegistrationRun, reg_cfg: RegistrationConfig) -> bool | str:
    """True where the run's poses keep the world's z up (the wall search needs it), else
    why not: a navigation with tilt whose tilt the registration keeps or fuses (a method
    that ``keeps_vertical``, 1, 2 and 4, with the open3d backend; method 3's and
    KISS-ICP's tilt is ICP's own)."""
    if run.nav is None or "tilt" not in run.nav.known:
        return "no navigation tilt: the world's vertical is unknown"
    if not method_class(reg_cfg.method).keeps_vertical or reg_cfg.backend != "open3d":
        return f"method {reg_cfg.method} with {reg_cfg.backend}: the poses' tilt is ICP's"
    return True


def graph_frames(frames: pd.DataFrame, before: np.ndarray, result: GraphResult) -> pd.DataFrame:
    """The per-frame table ``frames`` (frames.csv) with the graph's columns: keyframe,
    loop_with (the frames an accepted loop closure ties this keyframe to, ';'-separated),
    graph_correction_m and graph_correction_deg (how far the graph moved the pose)."""
    after = result.trajectory.matrices()
    loops: dict[int, list[int]] = {}
    for lp in result.accepted_loops:
        a, b = lp["frames"]
        loops.setdefault(a, []).append(b)
        loops.setdefault(b, []).append(a)
    delta = np.linalg.inv(before) @ after
    out = frames.copy()
    n = len(out)
    out["keyframe"] = np.isin(np.arange(n), result.keyframes)
    out["loop_with"] = [";".join(str(m) for m in sorted(loops.get(k, []))) for k in range(n)]
    out["graph_correction_m"] = np.linalg.norm(after[:, :3, 3] - before[:, :3, 3], axis=1)
    out["graph_correction_deg"] = np.degrees(Rotation.from_matrix(delta[:, :3, :3]).magnitude())
    return out


def keyframe_collector(cfg: GraphConfig | None = None) -> KeyframeCollector:
    """A ``KeyframeCollector`` with the graph's keyframe settings, for ``register_recording``."""
    cfg = cfg or GraphConfig()
    return KeyframeCollector(cfg.keyframe_max_gap, cfg.keyframe_translation_m, cfg.keyframe_rotation_rad,
                             cfg.walls.block_px)


def write_loops(path: str | Path, result: GraphResult) -> None:
    """The loop-closure report (one entry per candidate: keyframes, frames, kind,
    fitness, RMSE, verification, optimiser verdict, residual, correction) and the
    keyframes, as JSON, atomically."""
    doc = {"keyframes": result.keyframes.tolist(), "nav_noise": None if result.nav_noise is None
           else {k: v for k, v in vars(result.nav_noise).items()},
           "timings_s": result.timings_s, "notes": result.notes, "walls": result.walls, "loops": result.loops}
    atomic_write_text(path, json.dumps(doc, indent=2, default=float) + "\n")
