"""Navdata made ready for fusion (``prepare`` → ``NavInputs``) and the fused result
(``NavResult``), with what both estimators (``tofmap.nav.complementary``,
``tofmap.nav.ekf``) take from the inputs: gravity, the gap after which the attitude
restarts, the odometry's world acceleration and the hard-iron fit from the turns."""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from tofmap.errors import TofmapError
from tofmap.nav import attitude as att
from tofmap.nav.calibration import Calibration, calibrate_still, fit_hard_iron
from tofmap.nav.config import NavConfig
from tofmap.nav.filters import iir_lowpass
from tofmap.nav.outliers import replace_outliers
from tofmap.read.navdata_text import NavData
from tofmap.units import STANDARD_GRAVITY

GRAVITY_W = np.array([0.0, 0.0, -STANDARD_GRAVITY])
#: after a gap shorter than this (s) the attitude carries on from before it; after a
#: longer one, tilt restarts from the accelerometer
CARRY_ATTITUDE_GAP_S = 5.0
#: low-pass (Hz) on the odometry velocity before it is differentiated into an acceleration
ODOMETRY_ACCEL_CUTOFF_HZ = 1.0


@dataclass
class NavInputs:
    """Navdata made ready for fusion: outliers replaced, biases removed, SI units, body
    axes. Optional streams are None when the recording lacks them."""

    t: np.ndarray
    rate_hz: float
    gyro: np.ndarray                       # (N, 3) rad/s
    accel: np.ndarray                      # (N, 3) m/s², specific force
    mag: np.ndarray | None                 # (N, 3) T
    firmware: np.ndarray | None            # (N, 3) roll, pitch, yaw (rad)
    state: np.ndarray | None               # (N,) AR.Drone control state
    odometry: np.ndarray | None            # (N, 2) vx, vy (m/s, body axes)
    altitude: np.ndarray | None            # (N,) m
    segments: list[slice]
    gaps: list[tuple[float, float]]
    still: tuple[float, float] | None
    calibration: Calibration | None
    outliers: dict[str, dict[str, int]]
    notes: list[str] = field(default_factory=list)
    #: steps removed from the firmware yaw / magnetometer heading (``tofmap.nav.yaw_steps.YawStep``)
    yaw_steps: list = field(default_factory=list)


@dataclass
class NavResult:
    """Fused states and what went into them. ``states`` columns: t (s), roll, pitch,
    yaw (rad, ZYX), qx qy qz qw (R_WB), vx vy vz (m/s, world), x y z (m, world),
    segment (gap-free stretch). ``sources`` holds the single-source attitudes
    (gyro, accel_mag, firmware, where present) and the fused one at the same times.
    ``known`` names the components the estimate has ("tilt": roll and pitch, "yaw",
    "position"); an accelerometer-only estimate (``tofmap.nav.tilt``) knows only the
    tilt, its other columns are placeholders (yaw arbitrary, velocity and position NaN)."""

    states: pd.DataFrame
    sources: dict[str, Rotation]
    inputs: NavInputs
    method: str
    known: tuple[str, ...] = ("tilt", "yaw", "position")

    def rotations(self) -> Rotation:
        return Rotation.from_quat(self.states[["qx", "qy", "qz", "qw"]].to_numpy())

    def compact(self, states: bool = True) -> "NavResult":
        """The states (``states=False``: None, for states already written) with the
        calibration, still period, gaps, outlier counts and notes, without the per-sample
        inputs (their arrays None) and single-source attitudes: what a registration run
        keeps (its files and the pose graph read only these), about 140 bytes a sample
        less, and 120 more without the states."""
        inputs = replace(self.inputs, t=None, gyro=None, accel=None, mag=None, firmware=None, state=None,
                         odometry=None, altitude=None)
        return NavResult(self.states if states else None, {}, inputs, self.method, self.known)

    @property
    def notes(self) -> list[str]:
        return self.inputs.notes


def _columns(table: pd.DataFrame, cols) -> np.ndarray:
    """A writable float copy of the columns (pandas may hand out read-only views)."""
    return np.array(table[list(cols)].to_numpy(dtype=float), dtype=float)


def _has(table: pd.DataFrame, cols) -> bool:
    return all(c in table for c in cols) and all(table[c].notna().any() for c in cols)


def segments_between_gaps(t: np.ndarray, gap_s: float) -> list[slice]:
    """Index ranges with no step longer than ``gap_s`` (non-increasing steps split too)."""
    dt = np.diff(t)
    cuts = np.flatnonzero((dt > gap_s) | (dt <= 0)) + 1
    bounds = np.concatenate([[0], cuts, [len(t)]])
    return [slice(int(a), int(b)) for a, b in zip(bounds[:-1], bounds[1:]) if b - a >= 2]


def prepare(nav: NavData, cfg: NavConfig, calibration: Calibration | None = None) -> NavInputs:
    """Replace outliers, find gaps, calibrate on the recording's still period (biases
    change from run to run: a given calibration contributes its hard-iron offset, and
    its biases only where the recording does not start still), subtract biases."""
    table = nav.table
    if nav.axes != "body":
        raise TofmapError(f"navigation needs body-axis navdata; this is in {nav.axes} axes", path=nav.path)
    for cols, what in ((("gx", "gy", "gz"), "gyroscope"), (("ax", "ay", "az"), "accelerometer")):
        if not _has(table, cols):
            raise TofmapError(f"navigation needs {what} columns {' '.join(cols)}", path=nav.path)
    notes: list[str] = []
    clean, outliers = replace_outliers(table, window=cfg.outlier_window)
    for col, c in outliers.items():
        if c["unrepaired"]:
            notes.append(f"{c['unrepaired']} '{col}' samples had no good neighbour and stay NaN")
    t = clean["t"].to_numpy(dtype=float).copy()
    rate = nav.rate_hz()
    still = None  # only this recording's own still period: a calibration file's is another recording's
    if cfg.calibrate_from_still:
        try:
            own = calibrate_still(table, rate)
            calibration = own if calibration is None else calibration.with_biases_from(own)
            still = (own.still_start_s, own.still_end_s)
        except TofmapError as exc:
            if calibration is None:
                notes.append(f"no still calibration ({exc.message}); biases not removed")
            else:
                notes.append(f"no still period ({exc.message}): biases taken from the calibration file")
    gyro = _columns(clean, ("gx", "gy", "gz"))
    acc = _columns(clean, ("ax", "ay", "az"))
    odo = _columns(clean, ("vx", "vy")) if _has(clean, ("vx", "vy")) else None
    if calibration is not None:
        gyro -= calibration.bias("gyro")
        acc -= calibration.bias("accel")
        if odo is not None:
            odo -= calibration.bias("odometry")[:2]
    mag = _columns(clean, ("mx", "my", "mz")) if _has(clean, ("mx", "my", "mz")) and cfg.use_magnetometer else None
    if mag is not None and calibration is not None and calibration.mag_hard_iron is not None:
        mag -= np.asarray(calibration.mag_hard_iron)
    firmware = _columns(clean, ("roll", "pitch", "yaw")) if _has(clean, ("roll", "pitch", "yaw")) else None
    state = clean["state"].to_numpy(dtype=float).copy() if "state" in clean else None
    alt = clean["altitude"].to_numpy(dtype=float).copy() if _has(clean, ("altitude",)) and cfg.use_altitude else None
    segments = segments_between_gaps(t, cfg.gap_s)
    gaps = [(float(t[s.start - 1]), float(t[s.start])) for s in segments[1:]]
    if gaps:
        notes.append(f"{len(gaps)} gaps longer than {cfg.gap_s} s: filters restarted after each")
    for cols in (gyro, acc):
        bad = ~np.isfinite(cols).all(axis=1)
        if bad.any():  # NaN never propagates: hold the last good sample
            cols[:] = pd.DataFrame(cols).ffill().bfill().to_numpy()
            notes.append(f"{int(bad.sum())} samples without a gyro/accelerometer value held from the last good one")
    return NavInputs(t, rate, gyro, acc, mag, firmware, state, odo, alt, segments, gaps, still, calibration,
                     outliers, notes)


def odometry_accel_world(inp: NavInputs, rot: Rotation, seg: slice) -> np.ndarray:
    """Horizontal world acceleration (N, 3) from the differentiated, low-passed odometry."""
    ts = inp.t[seg]
    vb = np.column_stack([inp.odometry[seg], np.zeros(len(ts))])
    vw = rot.apply(np.nan_to_num(vb))
    if len(ts) < 4 or inp.rate_hz / 2 <= ODOMETRY_ACCEL_CUTOFF_HZ:
        return np.zeros_like(vw)
    vw = iir_lowpass(vw, ODOMETRY_ACCEL_CUTOFF_HZ, inp.rate_hz)
    aw = np.gradient(vw, ts, axis=0)
    aw[:, 2] = 0.0
    return aw


def hard_iron_from_turns(inp: NavInputs, cuts=(), note: bool = True) -> np.ndarray | None:
    """Hard-iron offset (T) fitted over every gap-free stretch against its gyro
    attitude (good over such times, up to a yaw offset per stretch), the stretches also
    split at the sample indices ``cuts`` (steps of the magnetometer heading); noted
    (``note``) either way."""
    pieces = []
    for seg in inp.segments:
        bounds = [seg.start, *sorted(c for c in cuts if seg.start < c < seg.stop), seg.stop]
        pieces += [slice(a, b) for a, b in zip(bounds[:-1], bounds[1:]) if b - a >= 2]
    mags, atts = [], []
    for seg in pieces:
        f = inp.accel[seg]
        roll0, pitch0 = (a[0] for a in att.tilt_from_accel(f[:50].mean(axis=0, keepdims=True)))
        atts.append(att.integrate_gyro(inp.t[seg], inp.gyro[seg], Rotation.from_euler("ZYX", [0.0, pitch0, roll0])))
        mags.append(inp.mag[seg])
    offset = fit_hard_iron(mags, atts)
    if note:
        inp.notes.append(hard_iron_note(offset))
    return offset


def hard_iron_note(offset: np.ndarray | None) -> str:
    if offset is None:
        return "heading range too small to estimate the magnetometer's hard-iron offset"
    return f"magnetometer hard-iron offset estimated from the turns: {np.round(offset[:2] * 1e6, 2).tolist()} µT (x, y)"
