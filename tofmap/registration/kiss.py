"""KISS-ICP (Vizzo et al., RA-L 2023; the ``kiss-icp`` package) as a registration
backend and as a baseline for tofmap's methods.

KISS-ICP is made for LiDAR sweeps of up to ~100 m. Its defaults scale with the
range: the voxel size is ``max_range / 100`` (1 m for 100 m), the adaptive
threshold starts at 2 m and counts motions below 0.1 m as "no motion". For ToF
frames of 0.1–4 m the same ratios are used here: ``voxel_size = max_range / 100``
(4 cm at 4 m — KISS-ICP keeps frame points on a grid of half that, 2 cm, in its map
and registers the points of a 1.5 × grid, 6 cm), ``initial_threshold =
max_range / 50`` (8 cm) and ``min_motion_th = max_range / 1000`` (4 mm). No
deskewing: ToF frames are global-shutter (``data.deskew = False``; the timestamps
passed to ``register_frame`` are empty). Everything else is KISS-ICP's default
(20 points per voxel, up to 500 Gauss-Newton iterations, convergence 1e-4, its own
range crop to [min_range, max_range] and its voxel downsampling).

Motion prediction. ``KissICP.register_frame`` starts ICP from
``last_pose @ last_delta``, where ``last_delta`` is the previous frame's relative
motion (constant velocity); ``last_delta`` is a plain attribute and, with deskew off,
is used for nothing else. With ``priors`` (the navigation's camera poses T_WC at the
frame times), ``last_delta`` is set to the navigation's relative motion
N_k−1⁻¹·N_k before frame k is registered, so ICP starts from
T_k−1·(N_k−1⁻¹·N_k) — method 4's initial guess — and KISS-ICP's adaptive threshold
learns from the deviation of its result from that prediction. Where a prior is not
finite (a frame outside the navigation's coverage), KISS-ICP's own constant-velocity
prediction is kept for that frame.

Poses: KISS-ICP runs in its own frame (first frame at identity); the returned camera
poses T_WC (camera → world, metres) are that trajectory put on the first prior
(``priors[0]``), or on identity without priors.

As the registration backend (``tofmap register --backend kiss-icp``), ``KissIcp`` is a
registration method object (``tofmap.registration.methods.RegistrationMethod``) wrapping
method 3 or 4: the frame loop (``tofmap.registration.registrar.Registrar``) drives it like
any method, and it keeps its own map (``own_map``: no local map, no segment stitching,
each pose final at once).
"""
from __future__ import annotations

from typing import Iterable

import numpy as np
from tqdm import tqdm

from tofmap.registration.methods import FrameStep, RegistrationMethod


def kiss_config(max_range: float = 4.0, min_range: float = 0.1, voxel_size: float | None = None,
                max_points_per_voxel: int = 20, max_threads: int = 0):
    """A ``KISSConfig`` scaled to ``max_range`` (m) as described in the module docstring."""
    from kiss_icp.config import KISSConfig

    cfg = KISSConfig()
    cfg.data.max_range = float(max_range)
    cfg.data.min_range = float(min_range)
    cfg.data.deskew = False
    cfg.mapping.voxel_size = float(voxel_size) if voxel_size is not None else float(max_range) / 100.0
    cfg.mapping.max_points_per_voxel = int(max_points_per_voxel)
    cfg.adaptive_threshold.initial_threshold = float(max_range) / 50.0
    cfg.adaptive_threshold.min_motion_th = float(max_range) / 1000.0
    cfg.registration.max_num_threads = int(max_threads)
    return cfg


def _points(frame) -> np.ndarray:
    """(M, 3) float64 camera-frame points of a ``PreparedFrame`` (``.points`` property),
    a ``Frame`` (``.points()`` method) or an (M, 3) array."""
    if isinstance(frame, np.ndarray):
        pts = frame
    else:
        pts = frame.points
        if callable(pts):
            pts = pts()
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 3)
    return pts[np.isfinite(pts).all(axis=1)]


class KissOdometry:
    """KISS-ICP frame by frame: ``add(points)`` registers the next frame and returns its
    camera pose T_WC (4 × 4, metres), final at once (KISS-ICP does not revise poses).

    ``priors``: optional (N, 4, 4) navigation camera poses T_WC at the frame times; their
    relative motions are KISS-ICP's motion prediction (see the module docstring).
    KISS-ICP's own frame is put on ``origin`` (4 × 4), by default ``priors[0]`` where
    finite, else identity. ``voxel_size`` (m): default ``max_range / 100``."""

    def __init__(self, priors: np.ndarray | None = None, voxel_size: float | None = None, max_range: float = 4.0,
                 min_range: float = 0.1, max_points_per_voxel: int = 20, origin: np.ndarray | None = None):
        from kiss_icp.kiss_icp import KissICP

        self.odom = KissICP(kiss_config(max_range, min_range, voxel_size, max_points_per_voxel))
        if priors is not None:
            priors = np.asarray(priors, dtype=np.float64)
            if priors.ndim != 3 or priors.shape[1:] != (4, 4):
                raise ValueError(f"priors must be (N, 4, 4) camera poses, got {priors.shape}")
        self.priors = priors
        if origin is None:
            origin = priors[0] if priors is not None and len(priors) and np.isfinite(priors[0]).all() else np.eye(4)
        self.origin = np.asarray(origin, dtype=np.float64)
        self.frames = 0
        self._no_time = np.empty(0, dtype=np.float64)

    def add(self, frame) -> np.ndarray:
        """Register the next frame (a ``PreparedFrame``, ``Frame`` or (M, 3) array,
        camera frame, metres); its T_WC."""
        k, priors = self.frames, self.priors
        if priors is not None and k >= 1:
            if k >= len(priors):
                raise ValueError(f"{len(priors)} priors for more frames")
            a, b = priors[k - 1], priors[k]
            if np.isfinite(a).all() and np.isfinite(b).all():
                self.odom.last_delta = np.linalg.inv(a) @ b
        self.odom.register_frame(_points(frame), self._no_time)
        self.frames += 1
        return self.origin @ np.array(self.odom.last_pose, dtype=np.float64)


def kiss_odometry(frames: Iterable, priors: np.ndarray | None = None, voxel_size: float | None = None,
                  max_range: float = 4.0, min_range: float = 0.1, progress: bool = False,
                  max_points_per_voxel: int = 20) -> np.ndarray:
    """Camera poses T_WC (N, 4, 4) of ``frames`` (``PreparedFrame``s, ``Frame``s or
    (M, 3) arrays, camera frame, metres) registered by KISS-ICP (``KissOdometry``)."""
    odo = KissOdometry(priors, voxel_size, max_range, min_range, max_points_per_voxel)
    total = len(frames) if hasattr(frames, "__len__") else None
    poses = [odo.add(f) for f in tqdm(frames, total=total, desc="KISS-ICP", unit="frame", disable=not progress)]
    return np.stack(poses) if poses else np.empty((0, 4, 4))


class KissIcp(RegistrationMethod):
    """``method`` (one that the kiss-icp backend serves: ``kiss_prediction`` not None) run by
    KISS-ICP's odometry (``KissOdometry``) on each prepared frame's points. With the
    prediction "navigation" its priors are the navigation's camera poses ``nav_T_WC``
    (N, 4, 4, T_WC) where ``covered`` (NaN elsewhere: KISS-ICP's own prediction there);
    without, KISS-ICP's frame is put on the navigation's first pose where it covers frame
    0. Ranges (m) as the frame preparation's."""

    stitches = False
    own_map = True
    keeps_vertical = False

    def __init__(self, method: RegistrationMethod, nav_T_WC: np.ndarray | None, covered: np.ndarray | None,
                 max_range: float, min_range: float):
        super().__init__(method.cfg)
        self.method = method
        self.number, self.name, self.navigation = method.number, method.name, method.navigation
        self.kiss_prediction = method.kiss_prediction
        self.covered = covered
        # frames the navigation does not cover get no prior (NaN: KISS-ICP keeps its own prediction there)
        self.priors = np.where(covered[:, None, None], nav_T_WC, np.nan) \
            if method.kiss_prediction == "navigation" else None
        origin = None
        if self.priors is None and nav_T_WC is not None and covered[0]:  # start in the navigation's world
            origin = nav_T_WC[0]
        self.odometry = KissOdometry(self.priors, max_range=max_range, min_range=min_range, origin=origin)

    def first_pose(self, frame, nav: np.ndarray | None, covered: bool) -> tuple[np.ndarray, str]:
        return self.odometry.add(frame), kiss_source(self.priors, self.covered, 0)

    def register_frame(self, step: FrameStep, align) -> tuple[np.ndarray, str, None]:
        return self.odometry.add(step.frame), kiss_source(self.priors, self.covered, step.k), None

    def notes(self, frames) -> list[str]:
        return ["backend kiss-icp: no degeneracy handling and no segment stitching"]


def kiss_source(priors: np.ndarray | None, covered: np.ndarray | None, k: int) -> str:
    """frames.csv source of KISS-ICP's frame k: with the navigation's prior where it had
    one (the first frame: placed on it; later ones: the relative motion from frame k − 1,
    both covered), else KISS-ICP's own constant-velocity prediction: "no navigation" for
    an uncovered frame, "no navigation motion" for a covered one after an uncovered one."""
    if priors is None:
        return "kiss-icp"
    if not covered[k]:
        return "kiss-icp (no navigation)"
    return "kiss-icp (navigation prior)" if k == 0 or covered[k - 1] else "kiss-icp (no navigation motion)"
