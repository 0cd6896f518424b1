"""The four registration methods, frame by frame, against a local map.

Poses are T_WC (camera → world, 4 × 4) in the navigation world frame.
- Method 1, navigation only: T_k = N_k (the navigation's camera pose); the navigation
  must cover every frame.
- Method 2, weighted: the relative motion is the SE(3) blend of the navigation's
  N_k−1⁻¹·N_k and the ICP's T_k−1⁻¹·T_k^ICP with weight W_n — rotation by slerp,
  translation linearly (not the study's element-wise sum of matrices); the ICP runs
  from the constant-velocity guess, as in method 3.
- Method 3, ICP only: ICP from the constant-velocity guess T_k−1·(T_k−2⁻¹·T_k−1)
  (the first frame is placed by the navigation where there is one, else at the origin).
- Method 4, navigation then ICP: ICP from T_k−1·(N_k−1⁻¹·N_k), its result fused with
  the navigation's relative motion by their information (the ``Aligner``,
  ``tofmap.registration.icp``):
  the navigation's from its calibrated noise model over the frame interval
  (``tofmap.nav.noise.NavNoise``), ICP's from the point-to-plane normal equations plus
  its systematic frame-to-map error (``IcpConfig``). Where the geometry cannot
  constrain a direction the navigation's motion decides there; a result failing the
  fitness/RMSE checks is replaced by the navigation's (flagged). An innovation gate
  (``innovation_gate``) keeps the navigation's relative motion (flagged "nav (icp
  gated)") where ICP's translation disagrees with it beyond both their uncertainties.
  With a partial navigation prior (per-frame information on some components only,
  e.g. an accelerometer's tilt: ``tofmap.nav.tilt``) method 4 starts ICP from the
  constant-velocity guess moved toward the prior in the components it knows, by their
  variances (``Registrar._guess_fraction``: the constant-velocity guess's from its
  tilt error on the frames before), and fuses
  ICP's result with the prior by their information (``tilt_prior``: "fuse"), keeps
  the prior's components exactly ("keep"), or uses the prior for the guess only
  ("guess"); the other components come from ICP as in method 3.
ICP registers each frame to a local map of the last frames (world coordinates).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from tofmap.frames.prepare import FramePrepConfig, PreparedFrame
from tofmap.mapping.clouds import merged_at_poses
from tofmap.nav.noise import NavNoise
from tofmap.registration.aligner import EXACT_INFORMATION, ROTATION_KEPT, Aligner, Alignment
from tofmap.registration.icp import IcpConfig, Open3dPointToPlane
from tofmap.rigid import blend_se3, tilt_angle, up_rotation_to

METHODS = (1, 2, 3, 4)
BACKENDS = ("open3d", "kiss-icp")
#: weight of each new frame in the running mean of the constant-velocity guess's tilt error
#: (``Registrar._guess_fraction``): a memory of about the local map's ten frames
CV_TILT_MEMORY = 0.1
#: frames.csv source of a method-4 frame whose ICP translation the innovation gate refused
GATED_SOURCE = "nav (icp gated)"


@dataclass
class RegistrationConfig:
    """Settings of the registration stage (metres, seconds)."""

    method: int = 4
    backend: str = "open3d"            # or "kiss-icp" (methods 3 and 4: KISS-ICP's own odometry)
    nav_weight: float = 0.5            # W_n of method 2 (W_ICP = 1 − W_n)
    segment: int = 100                 # frames per segment; segments are stitched by ICP
    stitch: bool = True
    local_map_frames: int = 10
    #: the local map's frames are spaced this far apart in time (s): 10 frames span 2 s
    #: whatever the camera's rate (every frame at the Pico Flexx's 5 Hz, every 6th at a
    #: Kinect's 30 Hz — ten consecutive 30 Hz frames would span only 0.33 s of nearly one view)
    local_map_spacing_s: float = 0.2
    local_map_voxel_m: float = 0.05
    stitch_voxel_m: float = 0.1        # segment clouds are voxelised this coarsely for stitching
    #: method 4: True (default) keeps the navigation's rotation exactly (infinite information)
    #: and fuses the translation only; False fuses the rotation by information too, which
    #: lets ICP's small yaw bias leak in (workspace end yaw 0.95° against 0.53°: docs/registration.md)
    nav_rotation: bool = True
    #: method 4 (with nav_rotation): χ² quantile of the innovation gate (``innovation_gate``):
    #: beyond it the frame keeps the navigation's relative motion; None: no gate. 0.999: a
    #: false gate (one frame in 1,000 where both noise models hold) costs that frame only the
    #: navigation's own σ, a missed one puts an ICP jump into the map
    nav_gate_quantile: float | None = 0.999
    #: method 4 with a partial prior (accelerometer tilt): "fuse" by information, "keep" the
    #: prior's components exactly, or "guess" (initial guess only)
    tilt_prior: str = "fuse"
    time_offset_s: float | None = None  # camera − navdata clock; None: the recording's known offset
    max_sync_gap_s: float = 0.05
    frames: FramePrepConfig = field(default_factory=FramePrepConfig)
    icp: IcpConfig = field(default_factory=IcpConfig)


class LocalMap:
    """The last few registered frames (camera-frame clouds placed in the world at their
    poses), merged in world coordinates and voxelised on demand."""

    def __init__(self, frames: int, voxel: float):
        self.items: deque[list] = deque(maxlen=frames)   # [frame index, world-frame cloud]
        self.voxel = voxel
        self._merged: o3d.geometry.PointCloud | None = None

    def add(self, frame_index: int, cloud_camera: o3d.geometry.PointCloud, T_WC: np.ndarray) -> None:
        self.items.append([frame_index, o3d.geometry.PointCloud(cloud_camera).transform(T_WC)])
        self._merged = None

    def correct(self, correction: np.ndarray, from_frame: int) -> None:
        """Apply a world-frame correction to the entries from ``from_frame`` on."""
        for index, cloud in self.items:
            if index >= from_frame:
                cloud.transform(correction)
        self._merged = None

    def cloud(self) -> o3d.geometry.PointCloud:
        if self._merged is None:
            self._merged = merged_at_poses([c for _, c in self.items], None, self.voxel)
        return self._merged


def frame_row(k: int, frame: PreparedFrame, source: str, res: Alignment | None, covered: bool) -> dict:
    """One line of frames.csv: where frame k's pose came from, with ICP's diagnostics."""
    row = {"frame": k, "t": frame.t, "source": source, "nav_covered": bool(covered),
           "points": int(np.isfinite(frame.xyz[..., 2]).sum()), "registration_points": len(frame.cloud.points),
           "fitness": np.nan, "rmse_m": np.nan, "icp_accepted": None, "degenerate_directions": 0,
           "min_eigen": np.nan, "segment": 0}
    if res is not None:
        row.update(fitness=res.fitness, rmse_m=res.rmse, icp_accepted=res.accepted,
                   degenerate_directions=res.degenerate, min_eigen=float(res.eigenvalues[0]))
    return row


class Registrar:
    """Registers frames one at a time (``add``) by ``cfg.method``; every ``cfg.segment``
    frames the finished segment is stitched to the one before (methods 2–4) and handed,
    with its final poses, to ``on_final(frames, poses)``; ``finish()`` ends the last.
    Memory holds two segments of prepared frames at most."""

    def __init__(self, cfg: RegistrationConfig, nav_T_WC: np.ndarray | None, covered: np.ndarray | None,
                 on_final: Callable[[list[PreparedFrame], np.ndarray], None],
                 nav_information: np.ndarray | None = None, nav_noise: NavNoise | None = None,
                 aligner: Aligner | None = None):
        """``aligner`` registers frames to the local map and segments to each other (None:
        ``Open3dPointToPlane(cfg.icp)``). ``nav_information``: (N, 6, 6) information of each navigation camera pose in
        the world's rotation (1/rad²) and translation (1/m²) components, for a partial
        prior (method 4 only); None: a full navigation solution (methods 1, 2, 4).
        ``nav_noise``: the full navigation's noise model (method 4's fusion), usually
        from its still calibration (``NavNoise.from_calibration``); None: its defaults."""
        if cfg.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}")
        if nav_information is not None and cfg.method != 4:
            raise ValueError("a partial navigation prior serves method 4 only")
        if cfg.tilt_prior not in ("fuse", "keep", "guess"):
            raise ValueError(f"tilt_prior must be fuse, keep or guess, not {cfg.tilt_prior!r}")
        self.cfg = cfg
        self.aligner = aligner or Open3dPointToPlane(cfg.icp)
        self.nav_information = nav_information
        self.keyframe_every = 1                 # set by ``set_frame_period``
        self.uses_nav = cfg.method in (1, 2, 4)
        if self.uses_nav and nav_T_WC is None:
            raise ValueError(f"method {cfg.method} needs navigation poses")
        if cfg.method == 1 and covered is not None and not np.all(covered):
            raise ValueError("method 1 (navigation only) needs the navigation to cover every frame")
        self.nav, self.covered, self.on_final = nav_T_WC, covered, on_final
        self.nav_noise = nav_noise or NavNoise()
        self.gate_noise = self.nav_noise.with_bursts()   # the innovation gate's (``gates_icp``)
        self.cv_tilt_var: float | None = None   # method 4, partial prior: ``_guess_fraction``
        self.local = LocalMap(cfg.local_map_frames, cfg.local_map_voxel_m)
        self.poses: list[np.ndarray] = []
        self.rows: list[dict] = []
        self.stitches: list[dict] = []
        self.previous: tuple[list[PreparedFrame], list[int]] | None = None  # last finished segment
        self.current: list[PreparedFrame] = []
        self.current_idx: list[int] = []

    def add(self, frame: PreparedFrame) -> None:
        k = len(self.poses)
        if k and k % self.cfg.segment == 0:
            self._close_segment()
        T, row = self._register(k, frame)
        row["segment"] = k // self.cfg.segment
        self.poses.append(T)
        self.rows.append(row)
        if k % self.keyframe_every == 0:
            self.local.add(k, frame.cloud, T)
        self.current.append(frame)
        self.current_idx.append(k)

    @property
    def gates_icp(self) -> bool:
        """Whether method 4 tests ICP's translation against the full navigation's
        (``innovation_gate``): it keeps the navigation's rotation and has a quantile."""
        return (self.cfg.method == 4 and self.nav_information is None and self.cfg.nav_rotation
                and self.cfg.nav_gate_quantile is not None)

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
            if self.cfg.stitch and self.cfg.method != 1:
                self._stitch()
            self.on_final(self.previous[0], np.stack([self.poses[i] for i in self.previous[1]]))
        self.previous = (self.current, self.current_idx)
        self.current, self.current_idx = [], []

    def _stitch(self) -> None:
        """Align the current segment's merged cloud to the previous segment's."""
        from tofmap.registration.segments import stitch_correction

        prev_frames, prev_idx = self.previous
        weight = (1.0 - self.cfg.nav_weight) if self.cfg.method == 2 else 1.0
        corr, report = stitch_correction(
            [f.cloud for f in prev_frames], np.stack([self.poses[i] for i in prev_idx]),
            [f.cloud for f in self.current], np.stack([self.poses[i] for i in self.current_idx]),
            self.aligner, self.cfg.stitch_voxel_m, weight,
            keep_rotation=self.cfg.method == 4 and self.nav_information is None)
        report["segment_start_frame"] = self.current_idx[0]
        self.stitches.append(report)
        if report["accepted"]:
            first = self.current_idx[0]
            for i in range(first, len(self.poses)):
                self.poses[i] = corr @ self.poses[i]
            self.local.correct(corr, first)

    def _register(self, k: int, frame: PreparedFrame) -> tuple[np.ndarray, dict]:
        cfg, nav, covered = self.cfg, self.nav, self.covered
        cov = bool(covered[k]) if covered is not None else False
        if k == 0:  # every method starts in the navigation's world where there is one
            use = nav is not None and cov
            T = nav[0].copy() if use else np.eye(4)
            return T, frame_row(k, frame, "nav" if use else "origin", None, cov)
        nav_ok = self.uses_nav and cov and bool(covered[k - 1])
        prev = self.poses[-1]
        cv = prev @ (np.linalg.inv(self.poses[-2]) @ prev) if k >= 2 else prev.copy()
        nav_rel = np.linalg.inv(nav[k - 1]) @ nav[k] if nav_ok else None
        res = None
        if cfg.method == 1:
            T, source = nav[k].copy(), "nav"
        elif cfg.method == 3 or not nav_ok:
            res = self.aligner.align(frame.source, self.local.cloud(), cv, keep_prior_where_degenerate=False)
            T = res.T
            source = "icp" if res.accepted else "constant velocity (icp rejected)"
            if cfg.method != 3:  # uncovered, or covered after an uncovered frame: no relative motion
                source += " (no navigation)" if not cov else " (no navigation motion)"
        elif cfg.method == 2:
            res = self.aligner.align(frame.source, self.local.cloud(), cv, keep_prior_where_degenerate=False)
            T = prev @ blend_se3(nav_rel, np.linalg.inv(prev) @ res.T, cfg.nav_weight)
            source = "nav+icp blend" if res.accepted else "nav+constant velocity blend (icp rejected)"
        elif self.nav_information is not None:  # method 4, partial prior
            guess = _towards(cv, nav[k], self.nav_information[k], self._guess_fraction(self.nav_information[k]))
            info = self._prior_information(self.nav_information[k])
            # the prior knows only some components: elsewhere ICP decides, as in method 3
            res = self.aligner.align(frame.source, self.local.cloud(), guess, keep_prior_where_degenerate=False,
                                     prior_information=info)
            T = res.T
            if res.accepted:  # how far the constant-velocity guess's tilt was off
                miss = tilt_angle(cv[:3, :3], T[:3, :3]) ** 2
                self.cv_tilt_var = miss if self.cv_tilt_var is None else (
                    self.cv_tilt_var + CV_TILT_MEMORY * (miss - self.cv_tilt_var))
            source = "prior+icp" if res.accepted else "prior+constant velocity (icp rejected)"
        else:  # method 4
            info = self.nav_noise.information(nav_rel, frame.t - self.rows[-1]["t"], frame.t)  # since the previous frame
            if cfg.nav_rotation:
                info = info + ROTATION_KEPT
            res = self.aligner.align(frame.source, self.local.cloud(), prev @ nav_rel,
                                     keep_prior_where_degenerate=True, prior_information=info,
                                     systematic=cfg.icp.systematic())
            T = res.T
            gated = False
            if res.accepted and self.gates_icp:
                gate_info = self.gate_noise.information(nav_rel, frame.t - self.rows[-1]["t"], frame.t)
                d2, _, limit = innovation_gate(res, prev @ nav_rel, info[3:, 3:], gate_info[3:, 3:],
                                               cfg.nav_gate_quantile)
                gated = d2 > limit
            if gated:
                T = prev @ nav_rel
                source = GATED_SOURCE
            elif not res.accepted:
                source = "nav (icp rejected)"
            elif res.degenerate:
                source = f"nav+icp ({res.degenerate} directions from nav)"
            else:
                source = "nav+icp"
        return T, frame_row(k, frame, source, res, cov)

    def _guess_fraction(self, info: np.ndarray) -> float:
        """How far ICP's initial guess moves from the constant-velocity guess to a partial
        prior's tilt: by their variances, σ_cv² / (σ_cv² + σ_prior²), σ_cv² the running mean
        of the constant-velocity guess's squared tilt error against the registered poses
        (rad²), σ_prior² from the prior's information; wholly where the tilt is kept exactly
        (``tilt_prior`` "keep") or before any frame has been registered."""
        if self.cfg.tilt_prior == "keep" or self.cv_tilt_var is None:
            return 1.0
        lam = np.linalg.eigvalsh(info[:3, :3])
        lam = lam[_informed(lam)]
        if not len(lam):
            return 0.0
        var_prior = 1.0 / float(lam.mean())
        return self.cv_tilt_var / (self.cv_tilt_var + var_prior)

    def _prior_information(self, info: np.ndarray) -> np.ndarray:
        """The prior's information as ``cfg.tilt_prior`` uses it."""
        if self.cfg.tilt_prior == "fuse":
            return info
        projector = _range_projector(info)
        return EXACT_INFORMATION * projector if self.cfg.tilt_prior == "keep" else np.zeros((6, 6))


def innovation_gate(res: Alignment, prior: np.ndarray, weight_info_t: np.ndarray, gate_info_t: np.ndarray,
                    quantile: float) -> tuple[float, int, float]:
    """Mahalanobis test of ICP's translation against the navigation's, the rotation the
    prior's (``nav_rotation``): returns (d², degrees of freedom, χ² limit at ``quantile``).
    ``res``: the alignment fused with ``prior`` (4 × 4, T_WC) under the translation information
    ``weight_info_t`` (3 × 3, 1/m²); ``gate_info_t``: the navigation's translation
    information the gate assumes (its noise with the bursts). ICP's own estimate y (m,
    world axes, from the prior) over the directions its information H (translation
    block, floor included) constrains follows from the fused one δ: H·y = (H + Λ)·δ;
    its innovation covariance there is Σ_nav + H⁻¹. d² = 0, 0 dof where ICP constrains
    no translation."""
    from scipy.stats import chi2

    h = res.information[3:, 3:]
    mu, u = np.linalg.eigh(h)
    keep = mu > 1e-6 * max(float(mu.max()), 1e-300)       # below: ICP as good as silent there
    if not keep.any():
        return 0.0, 0, float("inf")
    u, mu = u[:, keep], mu[keep]
    delta = res.T[:3, 3] - prior[:3, 3]
    z = (u.T @ (h + weight_info_t) @ delta) / mu            # y in ICP's constrained directions
    s = u.T @ np.linalg.inv(gate_info_t) @ u + np.diag(1.0 / mu)
    dof = int(keep.sum())
    return float(z @ np.linalg.solve(s, z)), dof, float(chi2.ppf(quantile, dof))


def _informed(lam: np.ndarray) -> np.ndarray:
    """Which eigenvalues of an information matrix inform (above 1e-9 of the largest)."""
    return lam > 1e-9 * max(float(lam.max()), 1e-300)


def _range_projector(info: np.ndarray) -> np.ndarray:
    """Projector (6 × 6) onto the components an information matrix informs."""
    lam, vec = np.linalg.eigh(info)
    v = vec[:, _informed(lam)]
    return v @ v.T


def _towards(guess: np.ndarray, prior: np.ndarray, info: np.ndarray, fraction: float = 1.0) -> np.ndarray:
    """``guess`` (T_WC) moved to ``prior`` in the components ``info`` informs. Rotation:
    all three informed — the prior's; two (a tilt: all but the rotation about one world
    axis n) — the smallest world rotation that makes the guess see n where the prior
    sees it (about an axis ⟂ n, so the rotation about n stays the guess's); one — the
    rotation vector from the guess to the prior projected on it; of that world rotation
    ``fraction`` (0–1) of the angle. Translation: the difference projected on the
    informed subspace."""
    out = guess.copy()
    R_g, R_p = guess[:3, :3], prior[:3, :3]
    lam, vec = np.linalg.eigh(info[:3, :3])
    informed = _informed(lam)
    step = np.zeros(3)                                    # the world rotation (rotation vector, rad)
    if informed.all():
        step = Rotation.from_matrix(R_p @ R_g.T).as_rotvec()
    elif informed.sum() == 2:
        n = vec[:, ~informed][:, 0]                       # the axis the prior says nothing about
        seen = R_g @ (R_p.T @ n)                          # where the guess puts the prior's n
        step = Rotation.from_matrix(up_rotation_to(seen, n)).as_rotvec()
    elif informed.any():
        d = vec[:, informed]
        step = d @ (d.T @ Rotation.from_matrix(R_p @ R_g.T).as_rotvec())
    out[:3, :3] = Rotation.from_rotvec(float(np.clip(fraction, 0.0, 1.0)) * step).as_matrix() @ R_g
    if np.any(info[3:, 3:]):
        out[:3, 3] += _range_projector(info[3:, 3:]) @ (prior[:3, 3] - guess[:3, 3])
    return out


def register_frames(frames: Iterable[PreparedFrame], nav_T_WC: np.ndarray | None, covered: np.ndarray | None,
                    cfg: RegistrationConfig) -> tuple[np.ndarray, list[dict]]:
    """Poses (N, 4, 4) T_WC and one diagnostics row per frame, for frames in memory."""
    reg = Registrar(cfg, nav_T_WC, covered, lambda frames, poses: None)
    frames = list(frames)
    if len(frames) > 1:
        reg.set_frame_period(float(np.median(np.diff([f.t for f in frames]))))
    for f in frames:
        reg.add(f)
    return reg.finish(), reg.rows
