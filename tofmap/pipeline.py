"""The register stage composed in one place: ``register(recording, config)`` runs
navigation → sync → frame preparation → registration in stitched segments → the
optional pose graph → the map, as a ``RunConfig`` says, and ``Run.write(out)`` writes
the run folder's files. Reading the recording is the caller's (``config.read.open``)."""
from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, replace
from pathlib import Path

from tofmap.config import CONFIG_FILE, RunConfig, check
from tofmap.errors import TofmapError
from tofmap.read.config import ReadConfig
from tofmap.graph.keyframes import KeyframeCollector
from tofmap.graph.optimise import GraphConfig, GraphResult
from tofmap.graph.run import LOOPS_FILE, graph_frames, keyframe_collector, optimise_run, write_loops
from tofmap.mapping.build import MapConfig, rebuild_map, remap_worker
from tofmap.nav.calibration import Calibration
from tofmap.read.recording import Recording
from tofmap.read.selection import SELECTION_FILE, describe_selection, write_selection
from tofmap.registration.methods import RegistrationConfig
from tofmap.registration.pipeline import RegistrationRun, navigation_available, register_recording
from tofmap.run_files import write_run
from tofmap.sync_offset import TIME_OFFSET_FILE, TimeOffsetEstimate, offset_note, write_time_offset
from tofmap.sync_offset import estimate_time_offset as estimate_clock_offset


@dataclass
class Run:
    """What ``register`` made of a recording: the registration (after the pose graph,
    where it ran), the graph's result and the clock-offset estimate (None where not
    asked for), with the recording and configuration they came from. ``started``:
    ``time.perf_counter()`` at the start, for the run's wall time and frames/s;
    ``nav_folder``: where the navigation's files went during the run (None: held in
    ``registration.nav``)."""

    recording: Recording
    config: RunConfig
    registration: RegistrationRun
    graph: GraphResult | None
    time_offset: TimeOffsetEstimate | None
    started: float
    nav_folder: Path | None = None

    def write(self, out: str | Path, command: str | None = None) -> dict:
        """The run's files into the folder ``out``: the map, mesh, trajectory, per-frame
        table and navigation (``write_run``), config.toml (with ``command``, the command
        line), and selection.json, time_offset.json and loops.json where made; returns
        the summary written (summary.json, which lists them)."""
        out, rec, config = Path(out), self.recording, self.config
        run = self.registration
        if run.nav_files and self.nav_folder is not None and Path(self.nav_folder).resolve() != out.resolve():
            out.mkdir(parents=True, exist_ok=True)
            for name in run.nav_files:
                shutil.copyfile(Path(self.nav_folder) / name, out / name)
        extra = {CONFIG_FILE: lambda path: config.write(path, command)}
        if rec.selection is not None:
            extra[SELECTION_FILE] = lambda path: write_selection(path, rec)
        if self.time_offset is not None:
            extra[TIME_OFFSET_FILE] = lambda path: write_time_offset(path, self.time_offset)
        if self.graph is not None:
            extra[LOOPS_FILE] = lambda path: write_loops(path, self.graph)
        return write_run(out, run, rec, at_offset(config.registration, self.time_offset), config.map, self.started,
                         extra)


def register(recording: Recording, config: RunConfig | None = None, *, progress: bool = False,
             nav_folder: str | Path | None = None, started: float | None = None) -> Run:
    """Register ``recording`` (read and cut to its frames by the caller, e.g.
    ``config.read.open(path)``) as ``config`` says (None: the defaults): with
    ``estimate_time_offset`` the camera − navdata clock offset estimated first
    (``tofmap.sync_offset``, with the registration's frame preparation) and registered
    with where it is observable (else the registration's offset; the notes say which);
    the registration (``register_recording``); with ``global_graph`` the pose graph at
    that offset and the map at its poses (``globally_consistent``). ``nav_folder``: the
    folder the run will be written into, which takes the navigation's files as soon as
    its poses at the frame times are taken (the states are then not held); ``started``:
    ``time.perf_counter()`` at the start (default: now)."""
    started = time.perf_counter() if started is None else started
    config = RunConfig() if config is None else config
    if not isinstance(config, RunConfig):
        raise TofmapError(f"register takes a RunConfig, not a {type(config).__name__}")
    check(config)  # again: its fields may have been changed since it was made
    used = ReadConfig.of(recording)
    if not config.read.same_as(used):
        if not config.read.same_as(ReadConfig()):
            raise TofmapError(f"the configuration's [read] ({config.read}) is not how the recording was read "
                              f"({used}): open it with config.read.open(path)", path=recording.path)
        config = replace(config, read=used)  # the run's config.toml says how it was read
    cfg, map_cfg, nav_cfg = config.registration, config.map, config.navigation
    navigation_available(recording, cfg)  # a request the recording cannot serve fails before any work
    calibration = Calibration.load(config.calibration) if config.calibration is not None else None
    estimate = None
    if config.estimate_time_offset:
        estimate = estimate_clock_offset(recording, registration=cfg, nav_config=nav_cfg, calibration=calibration,
                                         progress=progress)
        cfg = at_offset(cfg, estimate)
    collected = keyframe_collector(config.graph) if config.global_graph else None
    run = register_recording(recording, cfg, map_cfg, nav_cfg, calibration, progress=progress,
                             nav_out=None if nav_folder is None else Path(nav_folder), keyframes=collected,
                             build_map=not config.global_graph)  # the graph maps once, after
    if recording.selection is not None:
        run.notes.append("selection: " + describe_selection(recording.selection))
    if estimate is not None:
        run.notes.append(offset_note(estimate))
    graph = None
    if config.global_graph:
        run, graph = globally_consistent(recording, run, cfg, map_cfg, config.graph, progress, collected,
                                         map_built=False)
    return Run(recording, config, run, graph, estimate, started, None if nav_folder is None else Path(nav_folder))


def at_offset(cfg: RegistrationConfig, estimate: TimeOffsetEstimate | None) -> RegistrationConfig:
    """``cfg`` at the estimated clock offset, where there is an estimate and it is observable."""
    return replace(cfg, time_offset_s=estimate.offset_s) if estimate is not None and estimate.observable else cfg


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
    worker = remap_worker(rec, reg_cfg.frames) if not map_built else None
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
        vmap, mesher, map_notes = rebuild_map(rec, result.trajectory.matrices(), map_cfg, reg_cfg.frames, progress, worker)
        timings["re-mapping" if map_built else "mapping"] = time.perf_counter() - t1
        notes += [n for n in map_notes if n not in notes]
    new = replace(run, trajectory=result.trajectory, frames=graph_frames(run.frames, before, result), voxel_map=vmap,
                  mesher=mesher, timings_s=timings, notes=notes)
    return new, result
