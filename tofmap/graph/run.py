"""The pose graph on a registration run: ``optimise_run`` takes what
``register_recording`` returned (with the keyframes it kept, or the recording, whose
frames are then re-read for the keyframes), ``rebuild_map`` re-reads and re-prepares
every frame and maps it at the corrected poses (the registration keeps only two
segments of frames in memory).
``register_to_folder`` is what ``tofmap register`` runs: the clock offset, the
registration, the graph and the files, each stage as asked."""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from tofmap.atomic import atomic_write_text
from tofmap.config import CONFIG_FILE, RunConfig
from tofmap.errors import TofmapError
from tofmap.frames.prefetch import PreparedFrames
from tofmap.frames.prepare import prepare_frame
from tofmap.graph.keyframes import KeyframeCollector, prepared_keyframes, select_keyframes
from tofmap.graph.optimise import GraphConfig, GraphResult, nav_noise_from, optimise_keyframes
from tofmap.graph.walls import wall_search_points
from tofmap.mapping.mesh import TsdfMesher
from tofmap.mapping.voxel_map import VoxelMap
from tofmap.nav.calibration import Calibration
from tofmap.read.recording import Recording
from tofmap.read.selection import SELECTION_FILE, describe_selection, write_selection
from tofmap.registration.methods import RegistrationConfig
from tofmap.registration.pipeline import (MapConfig, RegistrationRun, map_model, navigation_kind,
                                          register_recording, write_run)
from tofmap.sync_offset import TIME_OFFSET_FILE, TimeOffsetEstimate, offset_note, write_time_offset
from tofmap.sync_offset import estimate_time_offset as estimate_clock_offset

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
                                wall_points=wall_points if vertical is True else None, progress=progress)
    result.timings_s = {"keyframe_clouds": t_clouds, **result.timings_s}
    if vertical is not True and cfg.walls.enabled:
        result.notes.append(f"wall directions: not searched ({vertical})")
    if noise is None:
        result.notes.append("no navigation: odometry edges carry ICP information only")
    else:
        result.notes.append(f"navigation noise from {noise.source}")
    return result


def vertical_known(run: RegistrationRun, reg_cfg: RegistrationConfig) -> bool | str:
    """True where the run's poses keep the world's z up (the wall search needs it), else
    why not: a navigation with tilt whose tilt the registration keeps or fuses (methods
    1, 2 and 4 with the open3d backend; method 3's and KISS-ICP's tilt is ICP's own)."""
    if run.nav is None or "tilt" not in run.nav.known:
        return "no navigation tilt: the world's vertical is unknown"
    if reg_cfg.method == 3 or reg_cfg.backend != "open3d":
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


#: in mapping every REMAP_IN_CALLER-th frame is prepared in the caller's process and the
#: others by the worker process: the worker's share of reading and preparing is then about
#: the caller's share plus its integration into the map, so both cores stay busy
REMAP_IN_CALLER = 3


def remap_worker(rec: Recording, reg_cfg: RegistrationConfig | None = None) -> PreparedFrames:
    """The frame-preparation worker of ``rebuild_map`` (its frames, without the
    registration's clouds), which may be started ahead so that its start-up overlaps other
    work: in a worker process, every frame but each REMAP_IN_CALLER-th (the caller
    prepares those); where it would be a thread (short recordings, frame sources that
    cannot be pickled), every frame, as the caller must then not read frames itself."""
    reg_cfg = reg_cfg or RegistrationConfig()
    frame_cfg = replace(reg_cfg.frames, clouds=False)
    n = 0 if rec.frames is None else len(rec.frames)
    worker = PreparedFrames(rec.frames, frame_cfg,
                            indices=[k for k in range(n) if k % REMAP_IN_CALLER != REMAP_IN_CALLER - 1])
    if not worker.in_process:
        worker.close()
        worker = PreparedFrames(rec.frames, frame_cfg)
    return worker


def rebuild_map(rec: Recording, poses: np.ndarray, map_cfg: MapConfig | None = None,
                reg_cfg: RegistrationConfig | None = None, progress: bool = False,
                worker: PreparedFrames | None = None) -> tuple[VoxelMap, TsdfMesher | None, list[str]]:
    """The voxel map and mesher of every frame of ``rec`` re-prepared (``reg_cfg.frames``)
    and integrated at ``poses`` (N, 4, 4, T_WC), as the registration maps them (organised
    frames without the registration's clouds: the map uses the kept points only); and
    notes. ``worker``: ``remap_worker(rec, reg_cfg)`` started earlier (closed here)."""
    map_cfg = map_cfg or MapConfig()
    reg_cfg = reg_cfg or RegistrationConfig()
    n = 0 if rec.frames is None else len(rec.frames)
    with worker if worker is not None else remap_worker(rec, reg_cfg) as frames:
        if n != len(poses):
            raise TofmapError(f"{len(poses)} poses for {n} frames", path=rec.path)
        notes: list[str] = []
        vmap, mesher, integrate = map_model(rec, reg_cfg, map_cfg, notes)
        frame_cfg = replace(reg_cfg.frames, clouds=False)
        from_worker, served = iter(frames), set(frames.order)
        for k in tqdm(range(n), desc="mapping", unit="frame", disable=not progress, mininterval=0.5):
            prepared = next(from_worker, None) if k in served else prepare_frame(rec.frames[k], frame_cfg)
            if prepared is None or prepared.index != k:
                raise RuntimeError(f"the mapping worker returned frame "
                                   f"{None if prepared is None else prepared.index} for frame {k}")
            integrate([prepared], poses[k:k + 1])
    return vmap, mesher, notes


def keyframe_collector(cfg: GraphConfig | None = None) -> KeyframeCollector:
    """A ``KeyframeCollector`` with the graph's keyframe settings, for ``register_recording``."""
    cfg = cfg or GraphConfig()
    return KeyframeCollector(cfg.keyframe_max_gap, cfg.keyframe_translation_m, cfg.keyframe_rotation_rad,
                             cfg.walls.block_px)


def globally_consistent(rec: Recording, run: RegistrationRun, reg_cfg: RegistrationConfig, map_cfg: MapConfig,
                        cfg: GraphConfig | None = None, progress: bool = False,
                        collected: KeyframeCollector | None = None,
                        map_built: bool = True) -> tuple[RegistrationRun, GraphResult]:
    """``run`` after the pose graph: corrected trajectory, the per-frame table with the
    graph's columns (``graph_frames``), the map re-built at the corrected poses (kept
    when the optimiser did not run: the poses did not change), timings and notes added.
    ``collected``: the keyframes kept during the registration; ``map_built`` False: the
    registration left the map empty (``register_recording(build_map=False)``), so it is
    built here in any case (timing "mapping" instead of "re-mapping")."""
    t0 = time.perf_counter()
    before = run.trajectory.matrices()
    # the map is built in any case: its worker starts now, its start-up overlapping the graph
    worker = remap_worker(rec, reg_cfg) if not map_built else None
    try:
        result = optimise_run(rec, run, cfg, reg_cfg, progress, collected)
    except BaseException:
        if worker is not None:
            worker.close()
        raise
    timings = {**run.timings_s, "pose_graph": time.perf_counter() - t0}
    accepted = result.accepted_loops
    notes = run.notes + result.notes + [
        f"pose graph: {len(result.keyframes)} keyframes, {len(accepted)} of {len(result.loops)} loop candidates "
        f"accepted ({sum(not lp['verified'] for lp in result.loops)} rejected by verification, "
        f"{sum(lp['verified'] and not lp['kept_by_optimiser'] for lp in result.loops)} by the optimiser)"]
    vmap, mesher = run.voxel_map, run.mesher
    if result.optimised or not map_built:
        t1 = time.perf_counter()
        vmap, mesher, map_notes = rebuild_map(rec, result.trajectory.matrices(), map_cfg, reg_cfg, progress, worker)
        timings["re-mapping" if map_built else "mapping"] = time.perf_counter() - t1
        notes += [n for n in map_notes if n not in notes]
    new = replace(run, trajectory=result.trajectory, frames=graph_frames(run.frames, before, result), voxel_map=vmap,
                  mesher=mesher, timings_s=timings, notes=notes)
    return new, result


def write_loops(path: str | Path, result: GraphResult) -> None:
    """The loop-closure report (one entry per candidate: keyframes, frames, kind,
    fitness, RMSE, verification, optimiser verdict, residual, correction) and the
    keyframes, as JSON, atomically."""
    doc = {"keyframes": result.keyframes.tolist(), "nav_noise": None if result.nav_noise is None
           else {k: v for k, v in vars(result.nav_noise).items()},
           "timings_s": result.timings_s, "notes": result.notes, "walls": result.walls, "loops": result.loops}
    atomic_write_text(path, json.dumps(doc, indent=2, default=float) + "\n")


@dataclass
class RegisterOutput:
    """What ``register_to_folder`` did: the summary it wrote (summary.json), the run
    (after the graph, where it ran), the graph's result and the clock-offset estimate,
    None where not asked for."""

    summary: dict
    run: RegistrationRun
    graph: GraphResult | None
    time_offset: TimeOffsetEstimate | None


def register_to_folder(rec: Recording, out: str | Path, config: RunConfig | None = None,
                       calibration: Calibration | None = None, *, started: float | None = None,
                       progress: bool = True, command: str | None = None) -> RegisterOutput:
    """``tofmap register`` as ``config`` says (the recording ``rec`` read as its
    ``read`` says; ``calibration`` the file its ``calibration`` names): with
    ``estimate_time_offset``, the camera − navdata clock offset estimated first
    (``tofmap.sync_offset``, the registration's frame preparation) and registered with
    where it is observable (else the registration's offset; the run's notes say which);
    ``register_recording``; with ``global_graph``, the pose graph at that offset
    (``globally_consistent``); then ``write_run`` into ``out`` with config.toml
    (``config`` and ``command``, the command line), time_offset.json, loops.json and
    (for part of a recording) selection.json where made, listed in summary.json.
    ``started``: ``time.perf_counter()`` at the start (default: now), for the run's wall
    time and frames/s."""
    started = time.perf_counter() if started is None else started
    config = config or RunConfig()
    cfg, map_cfg, nav_cfg = config.registration, config.map, config.navigation
    navigation_kind(rec, cfg)  # a request the recording cannot serve fails before any work
    est = None
    if config.estimate_time_offset:
        est = estimate_clock_offset(rec, registration=cfg, nav_config=nav_cfg, calibration=calibration, progress=progress)
        if est.observable:
            cfg = replace(cfg, time_offset_s=est.offset_s)
    collected = keyframe_collector(config.graph) if config.global_graph else None
    run = register_recording(rec, cfg, map_cfg, nav_cfg, calibration, progress=progress, nav_out=Path(out),
                             keyframes=collected, build_map=not config.global_graph)  # the graph maps once, after
    extra = {CONFIG_FILE: lambda path: config.write(path, command)}
    if rec.selection is not None:
        run.notes.append("selection: " + describe_selection(rec.selection))
        extra[SELECTION_FILE] = lambda path: write_selection(path, rec)
    if est is not None:
        run.notes.append(offset_note(est))
        extra[TIME_OFFSET_FILE] = lambda path: write_time_offset(path, est)
    graph = None
    if config.global_graph:
        run, graph = globally_consistent(rec, run, cfg, map_cfg, config.graph, progress, collected, map_built=False)
        extra[LOOPS_FILE] = lambda path: write_loops(path, graph)
    summary = write_run(Path(out), run, rec, cfg, map_cfg, started, extra)
    return RegisterOutput(summary, run, graph, est)
