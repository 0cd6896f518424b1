"""Planar odometry: each scan matched against the current key scan (or its predecessor).

World frame: the first scan's logged pose when the log has poses (so the estimate
overlays the reference), else the origin. A new key scan is taken when the motion
from the key scan exceeds ``key_translation_m`` or ``key_rotation_rad`` (with
``keyscan=False``, every scan is the next one's reference). The matcher's initial
guess is the previous pose (constant position), or with ``odom_noise`` the logged
poses' motion plus Gaussian noise of the stated σ per scan step (a stand-in for
wheel or IMU odometry), or with ``odom_prior`` the motion of the log's own odometry
messages (CARMEN ODOM) between the scans' times; a match that did not converge then gives way to the prior's
pose (counted). ``coarse="auto"`` runs the coarse initial search
(tofmap.scan2d.coarse) when there is no prior. With ``ekf`` the chained
matches are fused with the log's IMU by tofmap.scan2d.ekf2d (``fuse_with_imu``).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from tqdm import tqdm

from tofmap.errors import TofmapError
from tofmap.scan2d.read.log import ScanLog
from tofmap.scan2d.scan import Match, Scan, compose, relative

MATCHERS = ("psm", "lines", "icp")


@dataclass(frozen=True)
class OdometryConfig:
    """How scans become a trajectory (metres, radians)."""

    matcher: str = "psm"
    keyscan: bool = True
    key_translation_m: float = 0.3
    key_rotation_rad: float = np.radians(15.0)
    odom_noise: tuple[float, float] | None = None   # σ (m per axis, rad) of the prior's step, or no prior
    odom_prior: bool = False                        # the log's own odometry messages (CARMEN ODOM) as the prior
    coarse: str = "auto"                            # "auto" (when there is no prior), "on", "off"
    seed: int = 0
    ekf: bool = False                               # fuse the matches with the log's IMU (tofmap.scan2d.ekf2d)

    @property
    def has_prior(self) -> bool:
        return self.odom_noise is not None or self.odom_prior

    def uses_coarse(self) -> bool:
        return self.coarse == "on" or (self.coarse == "auto" and not self.has_prior)


@dataclass
class OdometryResult:
    """World poses (N, 3) of the scans (the EKF's with ``config.ekf``, else the matcher's),
    the matcher's own chained poses, one Match per scan (None for the first), key flags."""

    poses: np.ndarray
    matcher_poses: np.ndarray
    matches: list[Match | None]
    is_key: np.ndarray
    references: np.ndarray                           # (N,) the scan each scan was matched against (row 0: 0)
    priors: np.ndarray | None
    config: OdometryConfig
    elapsed_s: float
    notes: list[str] = field(default_factory=list)
    ekf: dict | None = None                          # what the filter did (counts), with config.ekf


def matcher_function(name: str, coarse: bool) -> Callable[[Scan, Scan, np.ndarray], Match]:
    """The matcher ``name`` as f(reference, current, initial) → Match."""
    if name == "psm":
        from tofmap.scan2d.psm import PSMConfig, match_psm

        cfg = PSMConfig(coarse=coarse)
        return lambda ref, cur, init: match_psm(ref, cur, init, cfg)
    if name == "icp":
        from tofmap.scan2d.icp2d import ICPConfig, match_icp

        cfg = ICPConfig(coarse=coarse)
        return lambda ref, cur, init: match_icp(ref, cur, init, cfg)
    if name == "lines":
        from tofmap.scan2d.lines import LineConfig, match_lines

        cfg = LineConfig(coarse=coarse)
        return lambda ref, cur, init: match_lines(ref, cur, init, cfg)
    raise TofmapError(f"unknown matcher '{name}'; known: {', '.join(MATCHERS)}")


def noisy_priors(log: ScanLog, sigma: tuple[float, float], seed: int) -> np.ndarray:
    """Per-step motion priors (N, 3): the logged poses' step k−1 → k plus N(0, σ²) noise
    (row 0 unused)."""
    if not log.has_poses:
        raise TofmapError("--odom-noise needs scans with logged poses (CARMEN, a text log with poses, or a "
                          "ToF recording with ground truth)", path=log.path)
    rng = np.random.default_rng(seed)
    priors = np.zeros((len(log), 3))
    for k in range(1, len(log)):
        step = relative(log.scans[k - 1].pose, log.scans[k].pose)
        priors[k] = step + rng.normal(0.0, [sigma[0], sigma[0], sigma[1]])
    return priors


def odometry_priors(log: ScanLog) -> tuple[np.ndarray, int]:
    """Per-step motion priors (N, 3) from the log's own odometry messages: the odometry pose
    at each scan's time (x, y interpolated linearly, θ along the shorter arc), its step
    k−1 → k (row 0 unused); and how many scans lie outside the odometry's time span (they
    get its first or last pose)."""
    if log.odometry is None or len(log.odometry) < 2:
        raise TofmapError("--prior odom needs odometry messages in the log (CARMEN ODOM lines)", path=log.path)
    t, x, y, theta = log.odometry.T
    ts = np.array([s.timestamp for s in log.scans])
    pose = np.column_stack([np.interp(ts, t, x), np.interp(ts, t, y), np.interp(ts, t, np.unwrap(theta))])
    priors = np.zeros((len(log), 3))
    for k in range(1, len(log)):
        priors[k] = relative(pose[k - 1], pose[k])
    return priors, int(np.count_nonzero((ts < t[0]) | (ts > t[-1])))


def run_odometry(log: ScanLog, config: OdometryConfig | None = None, progress: bool = False) -> OdometryResult:
    """Match every scan of ``log`` and chain the matches into world poses."""
    cfg = config or OdometryConfig()
    if len(log) < 2:
        raise TofmapError("a scan log needs at least 2 scans", path=log.path)
    if cfg.ekf and (log.imu is None or not len(log.imu.t)):
        raise TofmapError(f"--ekf needs IMU samples; a {log.format} log has none (ToF recordings bring their "
                          "navdata's)", path=log.path)
    match = matcher_function(cfg.matcher, cfg.uses_coarse())
    if cfg.matcher == "psm":
        from tofmap.scan2d.psm import bearing_step

        for k, scan in enumerate(log.scans):
            try:
                bearing_step(np.asarray(scan.angles, dtype=float))
            except ValueError as exc:
                raise TofmapError(f"scan {k + 1} (t = {scan.timestamp:g} s): {exc}", path=log.path) from None
    notes = []
    priors = None
    if cfg.odom_prior:
        if cfg.odom_noise is not None:
            raise TofmapError("--prior odom and --odom-noise exclude each other (both are the prior)", path=log.path)
        priors, outside = odometry_priors(log)
        if outside:
            notes.append(f"{outside} scans outside the odometry's time span: its first or last pose is used")
    elif cfg.odom_noise is not None:
        priors = noisy_priors(log, cfg.odom_noise, cfg.seed)
    n = len(log)
    poses = np.zeros((n, 3))
    if log.has_poses:
        poses[0] = log.scans[0].pose
    matches: list[Match | None] = [None]
    is_key = np.zeros(n, bool)
    is_key[0] = True
    references = np.zeros(n, dtype=int)
    key = 0
    started = time.perf_counter()
    for k in tqdm(range(1, n), desc=f"scan2d {cfg.matcher}", unit="scan", disable=not progress):
        guess = poses[k - 1] if priors is None else compose(poses[k - 1], priors[k])
        m = match(log.scans[key], log.scans[k], relative(poses[key], guess))
        references[k] = key
        poses[k] = compose(poses[key], m.pose) if m.converged or priors is None else guess
        matches.append(m)
        moved = relative(poses[key], poses[k])
        if not cfg.keyscan or np.hypot(moved[0], moved[1]) > cfg.key_translation_m \
                or abs(moved[2]) > cfg.key_rotation_rad:
            key = k
            is_key[k] = True
    failed = sum(1 for m in matches[1:] if not m.converged)
    if failed:
        used = "the prior's pose is used instead" if priors is not None else "their pose is used"
        notes.append(f"{failed} of {n - 1} matches did not converge ({used}; see scans.csv)")
    result = OdometryResult(poses, poses.copy(), matches, is_key, references, priors, cfg,
                            time.perf_counter() - started, notes)
    if cfg.ekf:
        fuse_with_imu(log, result)
    return result


def fuse_with_imu(log: ScanLog, result: OdometryResult) -> None:
    """Replace ``result.poses`` by the EKF's fusion of the matches with the log's IMU
    (tofmap.scan2d.ekf2d.fuse_scan_matches; each scan's match against its key scan is the
    measurement, ``reference_index``; σ from the match's residual, ``sigmas_from_matches``;
    non-converged matches are not used)."""
    from tofmap.scan2d.ekf2d import fuse_scan_matches, sigmas_from_matches

    times = np.array([s.timestamp for s in log.scans])
    fused = fuse_scan_matches(times, result.matcher_poses, sigmas_from_matches(result.matches), log.imu.t,
                              log.imu.yaw_rate, log.imu.accel_xy, reference_index=result.references)
    result.poses = fused.states[:, :3].copy()
    result.ekf = {"fused": bool(fused.fused), "increments_used": fused.increments_used,
                  "increments_rejected": fused.increments_rejected, "increments_missing": fused.increments_missing,
                  "unaided_intervals": fused.unaided_intervals}
    if fused.increments_rejected:
        result.notes.append(f"EKF: {fused.increments_rejected} matches failed the χ² gate (not used)")
