"""The registration of a recording: navigation → sync → frame preparation →
registration in stitched segments → voxel map and mesh, as a ``RegistrationRun``
(written by ``tofmap.run_files``). Memory stays bounded by two segments of frames and
the mapped volume, whatever the recording's length."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np
import open3d as o3d
import pandas as pd
from tqdm import tqdm

from tofmap.errors import TofmapError
from tofmap.frames.prefetch import PreparedFrames
from tofmap.frames.prepare import PreparedFrame
from tofmap.mapping.build import MapConfig, map_model
from tofmap.mapping.mesh import TsdfMesher
from tofmap.mapping.voxel_map import VoxelMap
from tofmap.nav.calibration import Calibration
from tofmap.nav.config import NavConfig
from tofmap.nav.estimate import estimate_navigation
from tofmap.nav.inputs import NavResult
from tofmap.nav.noise import NavNoise
from tofmap.nav.outputs import write_states
from tofmap.nav.priors import navigation_camera_poses, tilt_prior_poses
from tofmap.read.recording import Recording
from tofmap.registration.methods import (BACKENDS, FULL_NAVIGATION, FULL_OR_TILT, METHODS, NO_NAVIGATION,
                                         RegistrationConfig, RegistrationMethod, method_class, method_list)
from tofmap.registration.registrar import Registrar
from tofmap.sync import Coverage, format_runs, index_runs
from tofmap.trajectory import Trajectory, write_tum


class FrameObserver(Protocol):
    """Given each segment's frames with their final poses as they are mapped (the pose
    graph's keyframe collector, ``tofmap.graph.keyframes``)."""

    def add(self, frames: list[PreparedFrame], poses: np.ndarray) -> None:
        """``frames`` at ``poses`` ((N, 4, 4) T_WC, world ← camera, m)."""


@dataclass
class RegistrationRun:
    """What a registration produced: camera poses, per-frame diagnostics, stitching
    reports, the navigation used (and its camera poses T_WC at the frame times with
    their covered mask, where there was a prior), the map and mesh, and timings."""

    trajectory: Trajectory
    frames: pd.DataFrame
    stitches: list[dict]
    nav: NavResult | None
    voxel_map: VoxelMap | None          # None: the map is the TSDF's surface (``mesher``)
    mesher: TsdfMesher | None
    timings_s: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    nav_poses: np.ndarray | None = None     # (N, 4, 4) T_WC the registration's prior
    nav_covered: np.ndarray | None = None   # (N,) bool
    nav_files: list[str] = field(default_factory=list)  # navigation files written already (nav.states None)

    def map_cloud(self, min_voxel_count: int = 1) -> o3d.geometry.PointCloud:
        """The point map (world frame, m): the TSDF's surface points, or the voxel means
        (without the voxels seen fewer than ``min_voxel_count`` times, when above 1)."""
        return self.map_points(min_voxel_count)[0]

    def map_points(self, min_voxel_count: int = 1) -> tuple[o3d.geometry.PointCloud, np.ndarray | None]:
        """``map_cloud`` and each of its points' mean amplitude (sensor units, NaN where
        none was seen), or None where the frames had no amplitude."""
        if self.voxel_map is None:
            return self.mesher.surface()
        vmap = self.voxel_map.denoise(min_count=min_voxel_count) if min_voxel_count > 1 else self.voxel_map
        return vmap.to_open3d(), vmap.amplitudes()


def write_navigation_files(out: Path, nav: NavResult) -> list[str]:
    """``nav_trajectory.tum`` (world ← body, navdata clock) and ``nav_states.csv`` into
    ``out``; returns their names."""
    out.mkdir(parents=True, exist_ok=True)
    st = nav.states
    write_tum(out / "nav_trajectory.tum", Trajectory(st["t"].to_numpy(), st[["x", "y", "z"]].to_numpy(),
                                                    nav.rotations()),
              comment="tofmap navigation: world <- body, navdata clock")
    write_states(out / "nav_states.csv", nav)
    return ["nav_trajectory.tum", "nav_states.csv"]


def registration_timing(build_map: bool) -> str:
    """The timings key of the registration pass: with the map, or without (built later)."""
    return "registration_and_mapping" if build_map else "registration"


def navigation_available(rec: Recording, cfg: RegistrationConfig) -> tuple[bool, bool]:
    """(a full navigation: gyroscope and accelerometer in body axes, an accelerometer
    only) of ``rec``; raises TofmapError where ``cfg``'s method or backend cannot run
    on it."""
    try:
        method = method_class(cfg.method)
    except ValueError:
        raise TofmapError(f"unknown method {cfg.method}; known: " + ", ".join(map(str, METHODS))) from None
    if cfg.backend not in BACKENDS:
        raise TofmapError(f"unknown registration backend '{cfg.backend}'; known: " + ", ".join(BACKENDS))
    table = rec.navdata.table if rec.navdata is not None else {}
    has_nav = rec.navdata is not None and rec.navdata.axes == "body" and \
        all(c in table for c in ("gx", "gy", "gz", "ax", "ay", "az"))
    accel_only = not has_nav and all(c in table for c in ("ax", "ay", "az"))
    if method.navigation == FULL_NAVIGATION and not has_nav or \
            method.navigation == FULL_OR_TILT and not (has_nav or accel_only):
        or_tilt = method.navigation == FULL_OR_TILT
        raise TofmapError(f"method {method.number} needs navigation data with a gyroscope and accelerometer in "
                          "body axes" + (f" (method {method.number}: or an accelerometer)" if or_tilt else "")
                          + "; this recording has none (use --method 3, ICP only)", path=rec.path)
    if cfg.backend == "kiss-icp":
        if method.kiss_prediction is None:
            served = method_list(n for n, m in METHODS.items() if m.kiss_prediction is not None)
            raise TofmapError(f"the kiss-icp backend serves {served}, not method {method.number}")
        if method.navigation == FULL_OR_TILT and accel_only:
            raise TofmapError("the kiss-icp backend takes a full navigation prior; an accelerometer-only "
                              "tilt prior needs --backend open3d", path=rec.path)
    return has_nav, accel_only


def register_recording(rec: Recording, cfg: RegistrationConfig | None = None, map_cfg: MapConfig | None = None,
                       nav_cfg: NavConfig | None = None, calibration: Calibration | None = None,
                       progress: bool = True, nav_out: Path | None = None,
                       keyframes: FrameObserver | None = None, build_map: bool = True) -> RegistrationRun:
    """Register every frame of ``rec`` by ``cfg.method`` (``tofmap.registration.methods``)
    and ``cfg.backend`` and build the map. ``nav_out``:
    the folder the navigation's files go into as soon as its poses at the frame times are
    taken (``write_navigation_files``; the run then holds no navigation states); the
    navdata is released then too (``Recording.release_navdata``). ``keyframes``: given
    each frame with its final pose as it is mapped (a ``FrameObserver``).
    ``build_map`` False leaves the map empty, for a caller that maps the frames at other
    poses afterwards (the pose graph: ``tofmap.graph.run``)."""
    cfg = cfg or RegistrationConfig()
    map_cfg = map_cfg or MapConfig()
    if rec.frames is None or len(rec.frames) == 0:
        raise TofmapError("the recording has no ToF frames to register", path=rec.path)
    kind = navigation_available(rec, cfg)  # a request the recording cannot serve fails before the worker starts
    with PreparedFrames(rec.frames, cfg.frames) as prepared:  # preparing while the navigation runs
        return _register_prepared(rec, cfg, map_cfg, nav_cfg, calibration, progress, nav_out, prepared, kind, keyframes,
                         build_map)


def _register_prepared(rec: Recording, cfg: RegistrationConfig, map_cfg: MapConfig, nav_cfg: NavConfig | None,
              calibration: Calibration | None, progress: bool, nav_out: Path | None,
              prepared_frames: PreparedFrames, kind: tuple[bool, bool], keyframes: FrameObserver | None = None,
              build_map: bool = True) -> RegistrationRun:
    notes: list[str] = []
    timings: dict[str, float] = {}
    nav = None
    nav_T_WC = covered = None
    t0 = time.perf_counter()
    offset = rec.camera_offset_s if cfg.time_offset_s is None else cfg.time_offset_s
    has_nav, accel_only = kind  # navigation_available's
    method = method_class(cfg.method)
    nav_information = None
    if method.navigation == FULL_OR_TILT and accel_only:
        nav, nav_T_WC, covered, nav_information = tilt_prior_poses(rec, offset, cfg.max_sync_gap_s)
        notes.append(f"method {method.number} with the accelerometer's tilt as the only navigation prior "
                     f"({cfg.tilt_prior}); yaw and translation from ICP")
        notes += nav.notes
    if has_nav:  # a method needing no navigation uses it only to place the first frame
        try:
            nav = estimate_navigation(rec.navdata, nav_cfg, calibration)
        except TofmapError as exc:
            if method.navigation != NO_NAVIGATION:
                raise
            has_nav = False
            notes.append(f"navigation failed ({exc.message}): method {method.number} starts at the origin")
    if has_nav:
        nav_T_WC, covered = navigation_camera_poses(rec, nav, offset, cfg.max_sync_gap_s)
    coverage = None if nav_T_WC is None else \
        Coverage.of(nav.states["t"], rec.frames.timestamps, offset, cfg.max_sync_gap_s)  # the same mask as covered
    nav_files = []
    if nav is not None:  # the poses at the frame times are taken: the per-sample inputs go
        if nav_out is not None and "position" in nav.known:
            nav_files = write_navigation_files(Path(nav_out), nav)
        nav = nav.compact(states=not nav_files)
        rec.release_navdata()
    if coverage is not None:
        check_coverage(coverage, method, rec.path)
        if not coverage.complete:
            notes.append(coverage.describe() + (f"; method {method.number} takes only the first frame's pose from it"
                                                if method.navigation == NO_NAVIGATION else ""))
    timings["navigation"] = time.perf_counter() - t0

    vmap, mesher, map_frames = map_model(rec, cfg.frames, map_cfg, notes)

    def integrate(frames: list[PreparedFrame], poses: np.ndarray) -> None:
        if build_map:
            map_frames(frames, poses)
        if keyframes is not None:
            keyframes.add(frames, poses)

    nav_noise = None  # method 4's fusion; the navigation's still period in the camera clock
    if has_nav:
        still = None if nav.inputs.still is None else tuple(t + offset for t in nav.inputs.still)
        nav_noise = NavNoise.from_calibration(nav.inputs.calibration, still_s=still)
    registrar = Registrar(cfg, nav_T_WC, covered, integrate, nav_information, nav_noise)
    if len(rec.frames) > 1:
        registrar.set_frame_period(float(np.median(np.diff(rec.frames.timestamps))))
    t1 = time.perf_counter()
    removed: dict[str, int] = {}
    desc = "KISS-ICP" if registrar.method.own_map else f"registering (method {cfg.method})"
    for prepared in tqdm(prepared_frames, desc=desc,
                         unit="frame", disable=not progress, mininterval=0.5):
        for k, v in prepared.removed.items():
            removed[k] = removed.get(k, 0) + v
        registrar.add(prepared)
    poses = registrar.finish()
    timings[registration_timing(build_map)] = time.perf_counter() - t1
    frames = pd.DataFrame(registrar.rows)
    traj = Trajectory.from_matrices(rec.frames.timestamps, poses)
    notes.append(pose_sources_note(frames))
    notes.append("points removed: " + ", ".join(f"{k} {v}" for k, v in removed.items()))
    notes += registrar.method.notes(frames)
    return RegistrationRun(traj, frames, registrar.stitches, nav, vmap, mesher, timings, notes, nav_T_WC, covered,
                           nav_files)


def check_coverage(coverage: Coverage, method: type[RegistrationMethod] | RegistrationMethod, path: Path) -> None:
    """Raise TofmapError where the navigation covers no frame, or, for a method that needs
    it at every frame (``every_frame``: method 1, navigation only, has no other source of
    a pose), not every frame."""
    if not coverage.covered.any():
        raise TofmapError(f"no frame lies within the navigation's time span: {coverage.describe()}; "
                          "check the clocks or --time-offset", path=path)
    if method.every_frame and not coverage.complete:
        raise TofmapError(f"method {method.number} ({method.name}) has no pose for frames the navigation does "
                          f"not cover: {coverage.describe()}; use --method 4 (navigation, then ICP; ICP alone where "
                          "the navigation is missing) or --method 3 (ICP only)", path=path)


def pose_sources_note(frames: pd.DataFrame) -> str:
    """What each frame's pose came from, as frames.csv's ``source`` column says: each
    source with its count and frames."""
    by_source = frames.groupby("source", sort=False)["frame"]
    return "frame poses (frames.csv source): " + "; ".join(
        f"{source} {len(idx)} ({format_runs(index_runs(idx.to_numpy()))})" for source, idx in by_source)
