"""The frame loop: frames registered one at a time against a local map by a registration
method (``tofmap.registration.methods``), cut into segments that are stitched to each
other (``tofmap.registration.segments``). Poses are T_WC (camera → world, 4 × 4, metres)
in the navigation's world frame."""
from __future__ import annotations

from typing import Callable, Iterable

import numpy as np

from tofmap.frames.prepare import PreparedFrame
from tofmap.nav.noise import NavNoise
from tofmap.registration.aligner import Aligner
from tofmap.registration.methods import (FULL_OR_TILT, METHODS, NO_NAVIGATION, FrameStep,
                                         RegistrationConfig, RegistrationMethod, frame_row, method_class,
                                         method_list)
from tofmap.registration.segments import stitch_correction


def aligner_of(cfg: RegistrationConfig) -> Aligner:
    """The aligner ``cfg.aligner`` names (``ALIGNERS``), with ``cfg.icp``'s settings."""
    if cfg.aligner == "small-gicp":
        from tofmap.registration.gicp import SmallGicp

        return SmallGicp(cfg.icp)
    from tofmap.registration.icp import Open3dPointToPlane

    return Open3dPointToPlane(cfg.icp)


def registration_method(cfg: RegistrationConfig, nav_T_WC: np.ndarray | None, covered: np.ndarray | None,
                        nav_information: np.ndarray | None = None,
                        nav_noise: NavNoise | None = None) -> RegistrationMethod:
    """The method object of ``cfg.method`` (``METHODS``) run by ``cfg.backend``: the
    kiss-icp backend wraps it in ``tofmap.registration.kiss.KissIcp``."""
    method = method_class(cfg.method)(cfg, nav_information, nav_noise)
    if cfg.backend == "kiss-icp":
        from tofmap.registration.kiss import KissIcp

        return KissIcp(method, nav_T_WC, covered, cfg.frames.max_range_m, cfg.frames.min_range_m)
    return method


class Registrar:
    """Registers frames one at a time (``add``) by the method object of ``cfg.method``
    (``self.method``); every ``cfg.segment`` frames the finished segment is stitched to the
    one before (where the method stitches) and handed, with its final poses, to
    ``on_final(frames, poses)``; ``finish()`` ends the last. A method keeping its own map
    (``own_map``: KISS-ICP) hands each frame over as it is registered. Memory holds two
    segments of prepared frames at most."""

    def __init__(self, cfg: RegistrationConfig, nav_T_WC: np.ndarray | None, covered: np.ndarray | None,
                 on_final: Callable[[list[PreparedFrame], np.ndarray], None],
                 nav_information: np.ndarray | None = None, nav_noise: NavNoise | None = None,
                 aligner: Aligner | None = None):
        """``aligner`` registers frames to the local map and segments to each other (None:
        ``cfg.aligner``'s, ``aligner_of``). ``nav_information``: (N, 6, 6) information of each navigation camera pose in
        the world's rotation (1/rad²) and translation (1/m²) components, for a partial
        prior (method 4 only); None: a full navigation solution (methods 1, 2, 4).
        ``nav_noise``: the full navigation's noise model (method 4's fusion), usually
        from its still calibration (``NavNoise.from_calibration``); None: its defaults."""
        method_type = method_class(cfg.method)
        if nav_information is not None and method_type.navigation != FULL_OR_TILT:
            raise ValueError(f"a partial navigation prior serves "
                             f"{method_list(n for n, m in METHODS.items() if m.navigation == FULL_OR_TILT)} only")
        if cfg.tilt_prior not in ("fuse", "keep", "guess"):
            raise ValueError(f"tilt_prior must be fuse, keep or guess, not {cfg.tilt_prior!r}")
        self.cfg = cfg
        self.uses_nav = method_type.navigation != NO_NAVIGATION
        if self.uses_nav and nav_T_WC is None:
            raise ValueError(f"method {method_type.number} needs navigation poses")
        if method_type.every_frame and covered is not None and not np.all(covered):
            raise ValueError(f"method {method_type.number} ({method_type.name}) needs the navigation to cover every frame")
        self.method = registration_method(cfg, nav_T_WC, covered, nav_information, nav_noise)
        self.aligner = aligner or aligner_of(cfg)
        self.keyframe_every = 1                 # set by ``set_frame_period``
        self.nav, self.covered, self.on_final = nav_T_WC, covered, on_final
        self.local = self.aligner.local_map(cfg.local_map_frames, cfg.local_map_voxel_m)
        self.poses: list[np.ndarray] = []
        self.rows: list[dict] = []
        self.stitches: list[dict] = []
        self.previous: tuple[list[PreparedFrame], list[int]] | None = None  # last finished segment
        self.current: list[PreparedFrame] = []
        self.current_idx: list[int] = []

    def add(self, frame: PreparedFrame) -> None:
        k = len(self.poses)
        if self.method.own_map:  # one segment; each pose final at once
            T, row = self._register_frame(k, frame)
            self.poses.append(T)
            self.rows.append(row)
            self.on_final([frame], T[None])
            return
        if k and k % self.cfg.segment == 0:
            self._close_segment()
        T, row = self._register_frame(k, frame)
        row["segment"] = k // self.cfg.segment
        self.poses.append(T)
        self.rows.append(row)
        if k % self.keyframe_every == 0:
            self.local.add(k, frame, T)
        self.current.append(frame)
        self.current_idx.append(k)

    @property
    def gates_icp(self) -> bool:
        """Whether the method tests ICP's result against the navigation (``innovation_gate``)."""
        return self.method.gates_icp

    def set_frame_period(self, period_s: float) -> None:
        """Space the local map's frames ``cfg.local_map_spacing_s`` apart for frames
        ``period_s`` apart (every n-th frame, n ≥ 1)."""
        if np.isfinite(period_s) and period_s > 0:
            self.keyframe_every = max(1, int(round(self.cfg.local_map_spacing_s / period_s)))

    def finish(self) -> np.ndarray:
        """Close the last segment; the final poses (N, 4, 4)."""
        if self.current:
            self._close_segment()
        if self.previous is not None:
            self.on_final(self.previous[0], np.stack([self.poses[i] for i in self.previous[1]]))
            self.previous = None
        return np.stack(self.poses) if self.poses else np.empty((0, 4, 4))

    def _close_segment(self) -> None:
        if self.previous is not None:
            if self.cfg.stitch and self.method.stitches:
                self._stitch()
            self.on_final(self.previous[0], np.stack([self.poses[i] for i in self.previous[1]]))
        self.previous = (self.current, self.current_idx)
        self.current, self.current_idx = [], []

    def _stitch(self) -> None:
        """Align the current segment's merged cloud to the previous segment's."""
        prev_frames, prev_idx = self.previous
        corr, report = stitch_correction(
            [f.cloud for f in prev_frames], np.stack([self.poses[i] for i in prev_idx]),
            [f.cloud for f in self.current], np.stack([self.poses[i] for i in self.current_idx]),
            self.aligner, self.cfg.stitch_voxel_m, self.method.stitch_weight,
            keep_rotation=self.method.stitch_keeps_rotation)
        report["segment_start_frame"] = self.current_idx[0]
        self.stitches.append(report)
        if report["accepted"]:
            first = self.current_idx[0]
            for i in range(first, len(self.poses)):
                self.poses[i] = corr @ self.poses[i]
            self.local.correct(corr, first)

    def _register_frame(self, k: int, frame: PreparedFrame) -> tuple[np.ndarray, dict]:
        nav, covered = self.nav, self.covered
        cov = bool(covered[k]) if covered is not None else False
        if k == 0:
            T, source = self.method.first_pose(frame, nav, cov)
            return T, frame_row(k, frame, source, None, cov)
        nav_ok = self.uses_nav and cov and bool(covered[k - 1])
        prev = self.poses[-1]
        step = FrameStep(
            k, frame, prev, prev @ (np.linalg.inv(self.poses[-2]) @ prev) if k >= 2 else prev.copy(),
            nav[k] if nav is not None else None, np.linalg.inv(nav[k - 1]) @ nav[k] if nav_ok else None,
            cov, frame.t - self.rows[-1]["t"])
        T, source, res = self.method.register_frame(step, self._align_to_map(frame))
        return T, {**frame_row(k, frame, source, res, cov), **self.method.frame_columns()}

    def _align_to_map(self, frame: PreparedFrame):
        """``align(guess, **keywords)``: ``frame``'s source aligned to the local map."""
        return lambda guess, **kw: self.aligner.align(frame.source, self.local.target(), guess, **kw)


def register_frames(frames: Iterable[PreparedFrame], nav_T_WC: np.ndarray | None, covered: np.ndarray | None,
                    cfg: RegistrationConfig) -> tuple[np.ndarray, list[dict]]:
    """Poses (N, 4, 4) T_WC and one diagnostics row per frame, for frames in memory."""
    registrar = Registrar(cfg, nav_T_WC, covered, lambda frames, poses: None)
    frames = list(frames)
    if len(frames) > 1:
        registrar.set_frame_period(float(np.median(np.diff([f.t for f in frames]))))
    for f in frames:
        registrar.add(f)
    return registrar.finish(), registrar.rows
