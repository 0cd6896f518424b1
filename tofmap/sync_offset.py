"""The camera − navdata clock offset, estimated from the recording itself.

The rotation of the ICP-only odometry (method 3: the frames alone, on the camera
clock) is matched against the rotation integrated from the calibrated gyroscope (on
the navdata clock). For every window of ``window_s`` (frames k … k+m) the odometry's
body rotation r_k = Log(R_WB,k⁻¹·R_WB,k+m) — the mean body rate over the window times
its length, in body axes (camera rotation turned into body axes by the mounting
T_body_camera) — is compared with the gyro's over the shifted window
[t_k − d, t_k+m − d], where it is exact (the gyro attitude is integrated at 200 Hz and
slerped). The offset d (camera − navdata, docs/conventions.md: t_nav = t_camera − d)
minimises Σ_k ‖r_k − s·g_k(d)‖²_W with a free gain s (gyro scale error, ICP's
under-rotation) and per-axis weights W from the residuals' spread (MAD): a normalised
cross-correlation of the three axes jointly, over lags d₀ ± ``max_lag_s`` on a
``grid_step_s`` grid, refined on the continuous lag by a bounded scalar minimiser.

Windows longer than one frame interval help: ICP's rotation error grows slowly with
the window, while the signal (how much the rate changes across it) grows with it up
to the motion's time scale; 1 s gave the smallest σ on the simulated flight
(docs/sync.md).

The statistical uncertainty is the sandwich (Gauss–Newton with a Newey–West correction
for the overlapping, autocorrelated windows): var d = Σ_h w_h Σ_k u_k·u_k+h / H², u_k
the window's score, H the curvature, Bartlett weights w_h up to two window lengths;
σ adds ``icp_systematic_s`` in quadrature for ICP's own small lag (measured, see
docs/sync.md).

The offset is observable only with rotation whose rate changes: still recordings, or
a constant-rate turn, have none; then the estimate says "not observable" and is never
applied.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from scipy.optimize import minimize_scalar
from scipy.spatial.transform import Rotation, Slerp
from tqdm import tqdm

from tofmap.errors import TofmapError
from tofmap.nav import attitude as att
from tofmap.sync import increasing_stamps


@dataclass
class TimeOffsetConfig:
    """Settings of the clock-offset estimate (seconds, rad/s)."""

    window_s: float = 1.0              # rotation compared over windows this long (≥ one frame interval)
    max_lag_s: float = 0.5             # search d₀ ± this, d₀ the recording's known offset
    grid_step_s: float = 0.005         # coarse grid of the search, then refined continuously
    #: the odometry's RMS rotation rate over the windows below this: nothing to match (1 °/s)
    min_rms_rate_rad_s: float = np.radians(1.0)
    max_sigma_s: float = 0.02          # an estimate less certain than this is not observable
    min_correlation: float = 0.5       # normalised cross-correlation at the optimum, at least
    outlier_sigmas: float = 5.0        # windows with a residual beyond this many σ are left out
    #: systematic allowance added to σ in quadrature for ICP's lag: estimates ran 1.1 ms late on
    #: average (RMS 1.4 ms) on 8 simulated wiggle runs, ICP's rotation 1.7–2.1 ms late against
    #: the ground truth (docs/sync.md)
    icp_systematic_s: float = 0.0015
    max_gyro_gap_s: float = 0.05       # a window over a longer navdata gap is left out


@dataclass
class TimeOffsetEstimate:
    """The estimated camera − navdata offset ``offset_s`` (None when not observable)
    with its 1σ ``sigma_s`` (the statistical ``sigma_stat_s`` and ICP's systematic
    allowance); ``correlation_peak`` the normalised cross-correlation of odometry and
    gyro rotations at the optimum; ``gain`` the fitted gyro → odometry
    scale; counts of frames and windows used and left out; ``searched_s`` the lag
    range; ``notes`` what limited it."""

    observable: bool
    offset_s: float | None
    sigma_s: float | None
    correlation_peak: float | None
    gain: float | None
    prior_offset_s: float
    searched_s: tuple[float, float]
    frames_used: int
    windows_used: int
    windows_left_out: dict[str, int]
    rms_rate_deg_s: float
    window_s: float
    notes: list[str] = field(default_factory=list)
    sigma_stat_s: float | None = None      # the statistical part of sigma_s

    def to_dict(self) -> dict:
        return asdict(self)


def gyro_attitude(t: np.ndarray, gyro: np.ndarray) -> tuple[np.ndarray, Rotation, np.ndarray]:
    """The gyro integrated from identity (body axes; only relative rotations over short
    windows are used, so the start and the slow bias drift do not matter): increasing
    times (s), rotations, and the step to the next sample (s) for finding gaps."""
    t = np.asarray(t, float)
    keep = increasing_stamps(t)
    t, gyro = t[keep], np.asarray(gyro, float)[keep]
    if len(t) < 2:
        raise TofmapError("the navdata has fewer than two gyro samples")
    return t, att.integrate_gyro(t, gyro, Rotation.identity()), np.diff(t)


def odometry_body_rotations(rec, registration=None, progress: bool = False) -> tuple[np.ndarray, Rotation, np.ndarray]:
    """ICP-only odometry (method 3, no stitching, no map) over every frame of ``rec``:
    frame times (camera clock, s), body orientations R_WB = R_WC·R_BCᵀ, and whether
    each frame's pose came from an accepted ICP (frame 0: True)."""
    from dataclasses import replace

    from tofmap.frames.prepare import prepare_frame
    from tofmap.registration.methods import RegistrationConfig
    from tofmap.registration.registrar import register_frames

    cfg = replace(registration or RegistrationConfig(), method=3, stitch=False)
    n = len(rec.frames)
    frames = (prepare_frame(rec.frames[i], cfg.frames) for i in
              tqdm(range(n), desc="ICP odometry (clock offset)", unit="frame", disable=not progress, mininterval=0.5))
    poses, rows = register_frames(frames, None, None, cfg)
    accepted = np.array([k == 0 or bool(r["icp_accepted"]) for k, r in enumerate(rows)])
    R_BC = Rotation.from_matrix(np.asarray(rec.camera.T_body_camera)[:3, :3])
    return np.asarray(rec.frames.timestamps, float), Rotation.from_matrix(poses[:, :3, :3]) * R_BC.inv(), accepted


class _Matcher:
    """Odometry windows against the gyro over shifted windows; the cost and its parts."""

    def __init__(self, frame_t, R_body, start, stop, gyro_t, R_gyro):
        self.t0, self.t1 = frame_t[start], frame_t[stop]
        self.r = (R_body[start].inv() * R_body[stop]).as_rotvec()
        self.slerp = Slerp(gyro_t, R_gyro)
        self.span = (gyro_t[0], gyro_t[-1])
        self.w = np.ones(3)

    def gyro_windows(self, d: float) -> np.ndarray:
        """The gyro's rotation over each window shifted onto the navdata clock (t − d);
        windows are chosen inside the gyro's span for every lag searched (the clip only
        absorbs rounding)."""
        a, b = (np.clip(t - d, *self.span) for t in (self.t0, self.t1))
        return (self.slerp(a).inv() * self.slerp(b)).as_rotvec()

    def fit(self, d: float, mask=None) -> tuple[float, float, np.ndarray]:
        """(cost, gain, residuals (K, 3)) at lag d, windows ``mask`` (default: all)."""
        g = self.gyro_windows(d)
        r = self.r
        if mask is not None:
            g, r = g[mask], r[mask]
        gg = float((g * g * self.w).sum())
        gain = float((r * g * self.w).sum()) / gg if gg > 0 else 0.0
        e = r - gain * g
        return float((e * e * self.w).sum()), gain, e


def match_rotations(frame_t: np.ndarray, R_body: Rotation, usable: np.ndarray, gyro_t: np.ndarray,
                    R_gyro: Rotation, gyro_dt: np.ndarray, prior_offset_s: float = 0.0,
                    config: TimeOffsetConfig | None = None) -> TimeOffsetEstimate:
    """The offset d (camera − navdata, s) that best aligns the odometry's body rotations
    ``R_body`` at ``frame_t`` (camera clock; ``usable`` frames whose pose is trusted)
    with the gyro attitude ``R_gyro`` at ``gyro_t`` (navdata clock), searched over
    ``prior_offset_s`` ± ``config.max_lag_s``. See the module docstring."""
    cfg = config or TimeOffsetConfig()
    frame_t = np.asarray(frame_t, float)
    usable = np.asarray(usable, bool)
    lo, hi = prior_offset_s - cfg.max_lag_s, prior_offset_s + cfg.max_lag_s
    notes: list[str] = []
    n = len(frame_t)
    dt_frames = np.diff(frame_t)
    left_out: dict[str, int] = {}

    def result(observable, offset=None, sigma=None, corr=None, gain=None, frames=0, windows=0, rms=0.0):
        return TimeOffsetEstimate(observable, offset, sigma, corr, gain, prior_offset_s, (lo, hi), frames, windows,
                                  left_out, rms, cfg.window_s, notes)

    if n < 3 or not (dt_frames > 0).all():
        notes.append("not observable: fewer than 3 frames, or frame times not increasing")
        return result(False)
    m = max(1, int(round(cfg.window_s / float(np.median(dt_frames)))))
    start = np.arange(0, n - m)
    stop = start + m
    # a window needs every frame in it, its first included, placed by an accepted ICP
    bad_frame = np.r_[0, np.cumsum(~usable)]
    icp_ok = (bad_frame[stop + 1] - bad_frame[start]) == 0
    # … and gyro samples, without a gap, over its whole range for every lag searched
    a, b = frame_t[start] - hi, frame_t[stop] - lo
    inside = (a >= gyro_t[0]) & (b <= gyro_t[-1])
    big_gap = np.r_[0, np.cumsum(gyro_dt > cfg.max_gyro_gap_s)]
    ia = np.clip(np.searchsorted(gyro_t, a, side="right") - 1, 0, len(gyro_t) - 1)
    ib = np.clip(np.searchsorted(gyro_t, b, side="left"), 0, len(gyro_t) - 1)
    no_gap = (big_gap[ib] - big_gap[ia]) == 0
    keep = icp_ok & inside & no_gap
    for name, bad in (("icp rejected", ~icp_ok), ("outside the navdata", icp_ok & ~inside),
                      ("navdata gap", icp_ok & inside & ~no_gap)):
        if bad.any():
            left_out[name] = int(bad.sum())
    start, stop = start[keep], stop[keep]
    if len(start) < 10:
        notes.append(f"not observable: only {len(start)} windows of {m} frames with ICP and gyro both valid")
        return result(False, windows=len(start))
    mt = _Matcher(frame_t, R_body, start, stop, gyro_t, R_gyro)
    durations = mt.t1 - mt.t0
    rms_rate = float(np.sqrt(np.mean((mt.r ** 2).sum(axis=1) / durations ** 2)))
    frames_used = int(len(np.unique(np.concatenate([np.arange(s, e + 1) for s, e in zip(start, stop)]))))
    if rms_rate < cfg.min_rms_rate_rad_s:
        notes.append(f"not observable: the odometry barely rotates (RMS rate {np.degrees(rms_rate):.2f} °/s "
                     f"< {np.degrees(cfg.min_rms_rate_rad_s):.2f} °/s); the clock offset needs turning with a "
                     "changing rate")
        return result(False, frames=frames_used, windows=len(start), rms=float(np.degrees(rms_rate)))

    grid = np.arange(lo, hi + cfg.grid_step_s / 2, cfg.grid_step_s)
    mask = np.ones(len(start), bool)

    def solve() -> float:
        costs = np.array([mt.fit(d, mask)[0] for d in grid])
        i = int(np.argmin(costs))
        a_, b_ = grid[max(i - 1, 0)], grid[min(i + 1, len(grid) - 1)]
        return float(minimize_scalar(lambda d: mt.fit(d, mask)[0], bounds=(a_, b_), method="bounded",
                                     options={"xatol": 1e-6}).x)

    d = solve()
    for _ in range(2):  # per-axis weights from the residuals, outliers out, solve again
        _, _, e = mt.fit(d)
        scale = 1.4826 * np.median(np.abs(e[mask]), axis=0)
        scale = np.maximum(scale, 1e-4 * max(float(scale.max()), 1e-12))
        mt.w = 1.0 / scale ** 2
        z = np.sqrt(((e / scale) ** 2).sum(axis=1) / 3.0)
        mask = z <= cfg.outlier_sigmas
        d = solve()
    if (~mask).any():
        left_out["residual outlier"] = int((~mask).sum())
    cost, gain, e = mt.fit(d, mask)
    g = mt.gyro_windows(d)[mask]
    h = 1e-4
    dg = (mt.gyro_windows(d + h)[mask] - mt.gyro_windows(d - h)[mask]) / (2 * h)
    # residual e = r − s·g(d): ∂e/∂d = −s·g'(d); sandwich with the fit's weights W
    J = -gain * dg
    u = (J * e * mt.w).sum(axis=1)                                  # score per window
    H = float((J * J * mt.w).sum())
    lag = 2 * m  # Newey–West bandwidth: two window lengths (overlapping windows, ICP drift)
    S = float(u @ u)
    for hh in range(1, min(lag, len(u) - 1) + 1):
        S += 2.0 * (1.0 - hh / (lag + 1)) * float(u[hh:] @ u[:-hh])
    sigma_stat = float(np.sqrt(max(S, 0.0)) / H) if H > 0 else float("inf")
    sigma = float(np.hypot(sigma_stat, cfg.icp_systematic_s))
    r = mt.r[mask]
    corr = float((r * g * mt.w).sum() / np.sqrt((r * r * mt.w).sum() * (g * g * mt.w).sum()))
    est = result(True, d, sigma, corr, gain, frames_used, int(mask.sum()), float(np.degrees(rms_rate)))
    est.sigma_stat_s = sigma_stat
    reasons = []
    if not np.isfinite(sigma) or sigma > cfg.max_sigma_s:
        reasons.append(f"uncertainty ±{sigma * 1e3:.1f} ms above {cfg.max_sigma_s * 1e3:.0f} ms (the rotation "
                       "rate hardly changes)")
    if corr < cfg.min_correlation:
        reasons.append(f"odometry and gyro rotations correlate only {corr:.2f} (< {cfg.min_correlation:.2f})")
    if min(d - lo, hi - d) < 2 * cfg.grid_step_s:
        reasons.append(f"best lag {d * 1e3:+.1f} ms at the edge of the search range "
                       f"[{lo * 1e3:+.0f}, {hi * 1e3:+.0f}] ms")
    if reasons:
        est.notes.append("not observable: " + "; ".join(reasons) +
                         f" (best lag {d * 1e3:+.1f} ± {sigma * 1e3:.1f} ms, not applied)")
        est.observable, est.offset_s, est.sigma_s, est.sigma_stat_s = False, None, None, None
    return est


def estimate_time_offset(rec, nav=None, config: TimeOffsetConfig | None = None, registration=None,
                         nav_config=None, calibration=None, progress: bool = False) -> TimeOffsetEstimate:
    """Estimate recording ``rec``'s camera − navdata clock offset (s; t_nav = t_camera −
    offset) from ICP-only odometry against the calibrated gyro, searched around the
    recording's known ``[clock] camera_offset_s``. ``nav`` (a NavResult) supplies the
    calibrated gyro when it has been computed; otherwise the navdata is prepared
    (outliers, still calibration or ``calibration``) here. ``registration`` (a
    RegistrationConfig) sets the frame preparation and ICP of the odometry."""
    from tofmap.nav.config import NavConfig
    from tofmap.nav.inputs import prepare

    if rec.frames is None or len(rec.frames) == 0:
        raise TofmapError("the recording has no ToF frames: the clock offset needs them", path=rec.path)
    if nav is not None:
        inputs = nav.inputs
    else:
        if rec.navdata is None or rec.navdata.axes != "body" or \
                not all(c in rec.navdata.table for c in ("gx", "gy", "gz")):
            raise TofmapError("the clock offset needs navdata with a gyroscope in body axes; this recording has "
                              "none", path=rec.path)
        cfg_nav = nav_config or NavConfig()
        if calibration is not None:
            cfg_nav = calibration.apply_to(cfg_nav)
        inputs = prepare(rec.navdata, cfg_nav, calibration)
    gyro_t, R_gyro, gyro_dt = gyro_attitude(inputs.t, inputs.gyro)
    frame_t, R_body, accepted = odometry_body_rotations(rec, registration, progress)
    est = match_rotations(frame_t, R_body, accepted, gyro_t, R_gyro, gyro_dt, rec.camera_offset_s, config)
    if inputs.calibration is None:
        est.notes.append("gyro biases not removed (no still period): a constant bias barely affects the match")
    return est


def offset_note(est: TimeOffsetEstimate) -> str:
    """One line for a registration's notes: what was estimated and whether it was applied."""
    if est.observable:
        return (f"clock offset estimated and applied: {est.offset_s * 1e3:+.1f} ± {est.sigma_s * 1e3:.1f} ms "
                f"(camera − navdata, correlation {est.correlation_peak:.3f})")
    why = next((n for n in est.notes if n.startswith("not observable")), "not observable")
    return f"clock offset {why}; the known offset {est.prior_offset_s * 1e3:+.1f} ms was used"


def write_time_offset(path, est: TimeOffsetEstimate) -> None:
    """The estimate as JSON (seconds), written atomically."""
    import json

    from tofmap.atomic import atomic_write_text

    atomic_write_text(path, json.dumps(est.to_dict(), indent=2) + "\n")


TIME_OFFSET_FILE = "time_offset.json"


def format_time_offset(est: TimeOffsetEstimate) -> list[str]:
    """Lines for people (milliseconds, degrees)."""
    lo, hi = est.searched_s
    if est.observable:
        lines = [f"clock offset camera − navdata: {est.offset_s * 1e3:+.1f} ± {est.sigma_s * 1e3:.1f} ms (1σ)",
                 f"  correlation {est.correlation_peak:.3f}, gyro gain {est.gain:.3f}, "
                 f"{est.windows_used} windows of {est.window_s:g} s over {est.frames_used} frames, "
                 f"RMS rate {est.rms_rate_deg_s:.1f} °/s",
                 f"  known offset in recording.toml {est.prior_offset_s * 1e3:+.1f} ms; "
                 f"searched [{lo * 1e3:+.0f}, {hi * 1e3:+.0f}] ms"]
    else:
        lines = ["clock offset camera − navdata: not observable"]
    if est.windows_left_out:
        lines.append("  windows left out: " + ", ".join(f"{k} {v}" for k, v in est.windows_left_out.items()))
    lines += [f"  note: {n}" for n in est.notes]
    return lines
