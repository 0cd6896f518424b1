"""The four registration methods as objects behind one protocol (``RegistrationMethod``),
looked up by number in ``METHODS``; the frame loop that asks them is
``tofmap.registration.registrar.Registrar``.

Poses are T_WC (camera → world, 4 × 4) in the navigation world frame.
- Method 1, navigation only (``Navigation``): T_k = N_k (the navigation's camera pose);
  the navigation must cover every frame.
- Method 2, weighted (``Weighted``): the relative motion is the SE(3) blend of the
  navigation's N_k−1⁻¹·N_k and the ICP's T_k−1⁻¹·T_k^ICP with weight W_n — rotation by
  slerp, translation linearly (not the study's element-wise sum of matrices); the ICP runs
  from the constant-velocity guess, as in method 3.
- Method 3, ICP only (``IcpOnly``): ICP from the constant-velocity guess T_k−1·(T_k−2⁻¹·T_k−1)
  (the first frame is placed by the navigation where there is one, else at the origin).
- Method 4, navigation then ICP (``NavigationThenIcp``): ICP from T_k−1·(N_k−1⁻¹·N_k), its
  result fused with the navigation's relative motion by their information (the
  ``Aligner``, ``tofmap.registration.icp``):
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
  variances (``NavigationThenIcp._guess_fraction``: the constant-velocity guess's from its
  tilt error on the frames before), and fuses
  ICP's result with the prior by their information (``tilt_prior``: "fuse"), keeps
  the prior's components exactly ("keep"), or uses the prior for the guess only
  ("guess"); the other components come from ICP as in method 3.
Methods 2 and 4 register a frame without the navigation's relative motion (it or the
frame before uncovered) by ICP alone, as method 3. ICP registers each frame to a local
map of the last frames (world coordinates).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np
from scipy.spatial.transform import Rotation

from tofmap.frames.prepare import FramePrepConfig, PreparedFrame
from tofmap.nav.noise import NavNoise
from tofmap.registration.aligner import EXACT_INFORMATION, ROTATION_KEPT, Alignment, IcpConfig
from tofmap.registration.prior_check import PriorCheck
from tofmap.rigid import blend_se3, tilt_angle, up_rotation_to
from tofmap.sync import format_runs, index_runs

BACKENDS = ("open3d", "kiss-icp")
#: the aligners of the open3d backend (``tofmap.registration.registrar.aligner_of``)
ALIGNERS = ("small-gicp", "open3d")
#: what a method needs from the navigation (``RegistrationMethod.navigation``): nothing (a
#: navigation only places the first frame), a full navigation (gyroscope and accelerometer
#: in body axes), or that or an accelerometer-only tilt prior
NO_NAVIGATION, FULL_NAVIGATION, FULL_OR_TILT = "none", "full", "full or tilt"
#: weight of each new frame in the running mean of the constant-velocity guess's tilt error
#: (``NavigationThenIcp._guess_fraction``): a memory of about the local map's ten frames
CV_TILT_MEMORY = 0.1
#: frames.csv source of a method-4 frame whose ICP translation the innovation gate refused
GATED_SOURCE = "nav (icp gated)"


@dataclass
class RegistrationConfig:
    """Settings of the registration stage (metres, seconds)."""

    method: int = 4
    backend: str = "open3d"            # or "kiss-icp" (methods 3 and 4: KISS-ICP's own odometry)
    #: what registers frames to the local map and segments to each other (``ALIGNERS``):
    #: open3d's point-to-plane ICP, or small_gicp's GICP (faster, better on some recordings
    #: and worse on others: docs/registration_benchmark.md)
    aligner: str = "open3d"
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
    #: method 4: False (default) fuses the navigation's rotation with ICP's by information (as
    #: the prior check weighs it); True keeps it exactly and fuses the translation only
    nav_rotation: bool = False
    #: method 4 (with nav_rotation): χ² quantile of the innovation gate (``innovation_gate``):
    #: beyond it the frame keeps the navigation's relative motion; None: no gate. 0.999: a
    #: false gate (one frame in 1,000 where both noise models hold) costs that frame only the
    #: navigation's own σ, a missed one puts an ICP jump into the map
    nav_gate_quantile: float | None = 0.999
    #: method 4: the prior's stated noise checked against ICP's innovations over a sliding
    #: window and scaled up where they say it is worse (``tofmap.registration.prior_check``)
    adapt_prior: bool = True
    #: method 4 with a partial prior (accelerometer tilt): "fuse" by information, "keep" the
    #: prior's components exactly, or "guess" (initial guess only)
    tilt_prior: str = "fuse"
    time_offset_s: float | None = None  # camera − navdata clock; None: the recording's known offset
    max_sync_gap_s: float = 0.05
    frames: FramePrepConfig = field(default_factory=FramePrepConfig)
    icp: IcpConfig = field(default_factory=IcpConfig)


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


@dataclass
class FrameStep:
    """What the frame loop knows when frame k ≥ 1 arrives. Poses are T_WC (4 × 4, camera →
    world, metres) in the navigation's world frame."""

    k: int
    frame: PreparedFrame
    previous: np.ndarray                 # T_k−1, as registered
    constant_velocity: np.ndarray        # T_k−1·(T_k−2⁻¹·T_k−1); T_k−1 at k = 1
    nav: np.ndarray | None               # N_k, the navigation's camera pose (None: no navigation)
    nav_motion: np.ndarray | None        # N_k−1⁻¹·N_k where the method uses navigation and both are covered
    covered: bool                        # the navigation covers frame k
    dt: float                            # s since frame k−1


#: ``align(guess, **keywords)``: frame k's ``source`` cloud aligned to the local map from
#: ``guess`` (T_WC), the keywords ``Aligner.align``'s
AlignToMap = Callable[..., Alignment]


class RegistrationMethod:
    """One registration method: what the frame loop (``tofmap.registration.registrar``) asks.

    Class attributes: ``number`` and ``name``; ``navigation`` what it needs from the
    navigation (``NO_NAVIGATION``: none, a navigation only places the first frame;
    ``FULL_NAVIGATION``: gyroscope and accelerometer in body axes; ``FULL_OR_TILT``: that
    or an accelerometer-only tilt prior); ``every_frame``: the navigation must cover every
    frame; ``stitches``: segments are stitched; ``keeps_vertical``: the poses keep the
    navigation's tilt (the world's z up); ``kiss_prediction``: KISS-ICP's motion
    prediction when the kiss-icp backend runs it (``"constant velocity"`` or
    ``"navigation"``; None: the backend does not serve it); ``own_map``: the method keeps
    its own map (no local map, no segments, each pose final at once); ``options``: the
    ``RegistrationConfig`` fields only this method uses (elsewhere setting them is an
    error: ``tofmap.config``).

    Frame 0 is placed by ``first_pose``; frame k ≥ 1 by ``register``: ``guess`` (ICP's
    initial T_WC), ``prior_information`` (6 × 6 Λ of the guess, 1/rad², 1/m²; None),
    ``align`` (the aligner's ``Alignment`` against the local map) and ``fuse`` (the
    pose and frames.csv source from the alignment and the prior)."""

    number: int = 0
    name: str = ""
    navigation: str = NO_NAVIGATION
    every_frame: bool = False
    stitches: bool = True
    keeps_vertical: bool = True
    kiss_prediction: str | None = None
    own_map: bool = False
    options: tuple[str, ...] = ()

    def __init__(self, cfg: RegistrationConfig, nav_information: np.ndarray | None = None,
                 nav_noise: NavNoise | None = None):
        self.cfg = cfg

    @property
    def stitch_weight(self) -> float:
        """The share (0–1) of a segment's stitching correction applied, on SE(3)."""
        return 1.0

    @property
    def stitch_keeps_rotation(self) -> bool:
        """Whether stitching corrects the translation only."""
        return False

    @property
    def gates_icp(self) -> bool:
        """Whether ICP's result is tested against the navigation (``innovation_gate``)."""
        return False

    def first_pose(self, frame: PreparedFrame, nav: np.ndarray | None, covered: bool) -> tuple[np.ndarray, str]:
        """Frame 0's T_WC and source: the navigation's pose where it covers the frame, else
        the origin (every method starts in the navigation's world where there is one)."""
        use = nav is not None and covered
        return (nav[0].copy() if use else np.eye(4)), ("nav" if use else "origin")

    def register_frame(self, step: FrameStep, align: AlignToMap) -> tuple[np.ndarray, str, Alignment | None]:
        """Frame k's T_WC, frames.csv source and the alignment (None: no ICP). A method
        using the navigation registers a frame without its relative motion by ICP alone."""
        if self.navigation != NO_NAVIGATION and step.nav_motion is None:
            return icp_alone(step, align, " (no navigation)" if not step.covered else " (no navigation motion)")
        guess = self.guess(step)
        info = self.prior_information(step)
        res = self.align(align, guess, info)
        T, source = self.fuse(step, guess, info, res)
        return T, source, res

    def guess(self, step: FrameStep) -> np.ndarray:
        """ICP's initial guess T_WC: the constant-velocity guess."""
        return step.constant_velocity

    def prior_information(self, step: FrameStep) -> np.ndarray | None:
        """Λ (6 × 6) of the guess for the aligner; None: the aligner's result stands alone."""
        return None

    def align(self, align: AlignToMap, guess: np.ndarray, info: np.ndarray | None) -> Alignment:
        return align(guess, keep_prior_where_degenerate=False, prior_information=info)

    def fuse(self, step: FrameStep, guess: np.ndarray, info: np.ndarray | None,
             res: Alignment) -> tuple[np.ndarray, str]:
        """The pose and source from the alignment: ICP's result."""
        return res.T, "icp" if res.accepted else "constant velocity (icp rejected)"

    def notes(self, frames) -> list[str]:
        """Lines for the run's notes from its frames.csv table (a DataFrame)."""
        return []

    def frame_columns(self) -> dict:
        """frames.csv columns of its own for the frame just registered."""
        return {}


def icp_alone(step: FrameStep, align: AlignToMap, suffix: str = "") -> tuple[np.ndarray, str, Alignment]:
    """ICP from the constant-velocity guess, as method 3; ``suffix`` is added to the source."""
    res = align(step.constant_velocity, keep_prior_where_degenerate=False)
    return res.T, ("icp" if res.accepted else "constant velocity (icp rejected)") + suffix, res


class Navigation(RegistrationMethod):
    """Method 1: T_k = N_k, the navigation's camera pose; the navigation covers every frame."""

    number, name = 1, "navigation only"
    navigation = FULL_NAVIGATION
    every_frame = True
    stitches = False

    def register_frame(self, step: FrameStep, align: AlignToMap) -> tuple[np.ndarray, str, Alignment | None]:
        return step.nav.copy(), "nav", None


class Weighted(RegistrationMethod):
    """Method 2: the relative motion is the SE(3) blend (``blend_se3``) of the navigation's
    and ICP's (from the constant-velocity guess) with weight W_n = ``cfg.nav_weight``;
    stitching applies W_ICP = 1 − W_n of its correction."""

    number, name = 2, "weighted"
    options = ("nav_weight",)
    navigation = FULL_NAVIGATION

    @property
    def stitch_weight(self) -> float:
        return 1.0 - self.cfg.nav_weight

    def fuse(self, step: FrameStep, guess: np.ndarray, info: np.ndarray | None,
             res: Alignment) -> tuple[np.ndarray, str]:
        prev = step.previous
        T = prev @ blend_se3(step.nav_motion, np.linalg.inv(prev) @ res.T, self.cfg.nav_weight)
        return T, "nav+icp blend" if res.accepted else "nav+constant velocity blend (icp rejected)"


class IcpOnly(RegistrationMethod):
    """Method 3: ICP from the constant-velocity guess; the tilt is ICP's."""

    number, name = 3, "ICP only"
    keeps_vertical = False
    kiss_prediction = "constant velocity"

    def register_frame(self, step: FrameStep, align: AlignToMap) -> tuple[np.ndarray, str, Alignment | None]:
        return icp_alone(step, align)


class NavigationThenIcp(RegistrationMethod):
    """Method 4: ICP from T_k−1·(N_k−1⁻¹·N_k), fused with the navigation's relative motion
    by their information (``NavNoise.information``; the rotation kept with
    ``cfg.nav_rotation``), behind an innovation gate; with a partial prior
    (``nav_information``: (N, 6, 6), e.g. an accelerometer's tilt) ICP starts from the
    constant-velocity guess moved toward the prior (``towards_prior``) and is fused with it as
    ``cfg.tilt_prior`` says (module docstring)."""

    number, name = 4, "navigation then ICP"
    options = ("tilt_prior", "nav_rotation", "nav_gate_quantile", "adapt_prior")
    navigation = FULL_OR_TILT
    kiss_prediction = "navigation"

    def __init__(self, cfg: RegistrationConfig, nav_information: np.ndarray | None = None,
                 nav_noise: NavNoise | None = None):
        super().__init__(cfg)
        self.nav_information = nav_information
        self.nav_noise = nav_noise or NavNoise()
        self.gate_noise = self.nav_noise.with_bursts()   # the innovation gate's (``gates_icp``)
        self.cv_tilt_var: float | None = None            # partial prior: ``_guess_fraction``
        self.prior_check = PriorCheck() if cfg.adapt_prior else None
        #: the check learns from the frames where the prior is fused by its information
        self.learns = self.prior_check is not None and (nav_information is None or cfg.tilt_prior == "fuse")
        self.frame_scales: dict[str, float] = {}        # the check's scales used for the frame
        self.frame_stated: np.ndarray | None = None      # the frame's prior information as stated

    @property
    def stitch_keeps_rotation(self) -> bool:
        return self.nav_information is None

    @property
    def gates_icp(self) -> bool:
        """Whether ICP's translation is tested against the full navigation's
        (``innovation_gate``): it keeps the navigation's rotation and has a quantile."""
        return self.nav_information is None and self.cfg.nav_rotation and self.cfg.nav_gate_quantile is not None

    def guess(self, step: FrameStep) -> np.ndarray:
        if self.nav_information is None:
            return step.previous @ step.nav_motion
        info = self.nav_information[step.k]
        return towards_prior(step.constant_velocity, step.nav, info, self._guess_fraction(info))

    def stated_information(self, step: FrameStep) -> np.ndarray:
        """The prior's information as its noise model states it (6 × 6; 1/rad², 1/m²)."""
        if self.nav_information is not None:
            return self._prior_information(self.nav_information[step.k])
        return self.nav_noise.information(step.nav_motion, step.dt, step.frame.t)  # since the previous frame

    def prior_information(self, step: FrameStep) -> np.ndarray:
        info = self.frame_stated = self.stated_information(step)
        if self.prior_check is not None:
            self.frame_scales = self.prior_check.columns()
            info = self.prior_check.scaled(info)
        if self.nav_information is not None:
            return info
        return info + ROTATION_KEPT if self.cfg.nav_rotation else info

    def align(self, align: AlignToMap, guess: np.ndarray, info: np.ndarray | None) -> Alignment:
        if self.nav_information is not None:
            # the prior knows only some components: elsewhere ICP decides, as in method 3
            return align(guess, keep_prior_where_degenerate=False, prior_information=info)
        return align(guess, keep_prior_where_degenerate=True, prior_information=info,
                     systematic=self.cfg.icp.systematic())

    def fuse(self, step: FrameStep, guess: np.ndarray, info: np.ndarray | None,
             res: Alignment) -> tuple[np.ndarray, str]:
        T, source = self._fuse(step, guess, info, res)
        if self.learns:
            self.prior_check.observe(res, guess, self.frame_stated)   # for the frames after this
        return T, source

    def _fuse(self, step: FrameStep, guess: np.ndarray, info: np.ndarray | None,
              res: Alignment) -> tuple[np.ndarray, str]:
        T = res.T
        if self.nav_information is not None:
            if res.accepted:  # how far the constant-velocity guess's tilt was off
                miss = tilt_angle(step.constant_velocity[:3, :3], T[:3, :3]) ** 2
                self.cv_tilt_var = miss if self.cv_tilt_var is None else (
                    self.cv_tilt_var + CV_TILT_MEMORY * (miss - self.cv_tilt_var))
            return T, "prior+icp" if res.accepted else "prior+constant velocity (icp rejected)"
        if res.accepted and self.gates_icp:
            gate_info = self.gate_noise.information(step.nav_motion, step.dt, step.frame.t)
            if self.prior_check is not None:  # S = α·Σ_nav + β·H⁻¹ = β·(Σ_nav·α/β + H⁻¹)
                gate_info = self.prior_check.scaled(gate_info)
            d2, _, limit = innovation_gate(res, guess, info[3:, 3:], gate_info[3:, 3:], self.cfg.nav_gate_quantile)
            if self.prior_check is not None:
                d2 /= self.prior_check.aligner_scale["translation"]
            if d2 > limit:
                return guess.copy(), GATED_SOURCE
        if not res.accepted:
            return T, "nav (icp rejected)"
        if res.degenerate:
            return T, f"nav+icp ({res.degenerate} directions from nav)"
        return T, "nav+icp"

    def register_frame(self, step: FrameStep, align: AlignToMap) -> tuple[np.ndarray, str, Alignment | None]:
        self.frame_scales, self.frame_stated = {}, None
        return super().register_frame(step, align)

    def frame_columns(self) -> dict:
        """Per block (rotation, translation), as the prior check (``tofmap.registration.prior_check``)
        found them before the frame: ``prior_scale_*`` α and ``aligner_scale_*`` β (≥ 1, of the
        stated variances) and ``prior_weight_*`` β/α, how much the prior counted."""
        return dict(self.frame_scales)

    def notes(self, frames) -> list[str]:
        lines = []
        if self.gates_icp:
            lines.append(f"innovation gate (χ² quantile {self.cfg.nav_gate_quantile:g}): "
                         f"{int((frames['source'] == GATED_SOURCE).sum())} frames kept the navigation's relative "
                         f"motion (frames.csv source '{GATED_SOURCE}')")
        if self.prior_check is not None:
            lines += prior_scale_notes(frames, "navigation" if self.nav_information is None else "tilt")
        return lines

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


def prior_scale_notes(frames, prior: str) -> list[str]:
    """What the prior check did, from frames.csv's ``prior_scale_*`` and ``aligner_scale_*``
    columns: per block, the frames where the prior or ICP was found noisier than stated."""
    lines = []
    blocks = ("rotation",) if prior == "tilt" else ("rotation", "translation")
    for who, column_prefix in ((f"{prior} prior", "prior_scale"), ("ICP", "aligner_scale")):
        for name in blocks:
            column = f"{column_prefix}_{name}"
            if column not in frames:
                continue
            scale = frames[column].to_numpy(dtype=float)
            up = np.flatnonzero(scale > 1.0)
            if not len(up):
                lines.append(f"{who}'s {name}: the innovations fit its stated noise on every frame")
                continue
            lines.append(f"{who}'s {name} noisier than stated on {len(up)} of {int(np.isfinite(scale).sum())} frames "
                         f"(variance × {np.nanmedian(scale[up]):.3g} median, × {np.nanmax(scale):.3g} at most; "
                         f"{format_runs(index_runs(frames['frame'].to_numpy()[up]))}): weighed so "
                         f"(frames.csv {column}, prior_weight_{name})")
    return lines


#: the registration methods by number: a new method is a ``RegistrationMethod`` and an entry here
METHODS: dict[int, type[RegistrationMethod]] = {1: Navigation, 2: Weighted, 3: IcpOnly, 4: NavigationThenIcp}


def method_class(number: int) -> type[RegistrationMethod]:
    """The class of method ``number`` (``METHODS``); ValueError for an unknown one."""
    try:
        return METHODS[number]
    except (KeyError, TypeError):
        raise ValueError(f"method must be one of {tuple(METHODS)}") from None


def methods_where(test: Callable[[type[RegistrationMethod]], bool]) -> list[int]:
    """The numbers of the methods (``METHODS``) for which ``test(method class)`` holds."""
    return [number for number, method in METHODS.items() if test(method)]


def method_list(numbers: Iterable[int]) -> str:
    """"method 4", "methods 3 and 4", "methods 1, 2 and 4"."""
    numbers = [str(n) for n in numbers]
    if len(numbers) == 1:
        return f"method {numbers[0]}"
    return "methods " + ", ".join(numbers[:-1]) + " and " + numbers[-1]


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


def towards_prior(guess: np.ndarray, prior: np.ndarray, info: np.ndarray, fraction: float = 1.0) -> np.ndarray:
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


