"""Navigation accuracy against ground truth: attitude per source, velocity and position.

    python benchmarks/nav_accuracy.py [REC ...] [--markdown] [--plots DIR] [--seed N] [--sim-dir DIR]
                                      [--yaw-step DEG@SECONDS|DEG@takeoff]

Default set: the simulated ``workspace``, ``flight`` and ``yaw-holds`` recordings
(simulated into a temporary folder in this run, fixed seeds, printed) and the real
AR.Drone 2.0 flight ``../shared/data/ardrone2/getExpData7_24_8.mat`` (relative to the
repository; skipped with a reason if absent). Recordings named on the command line
(any layout ``open_recording`` reads, with ground truth) replace the default set.

Per recording:
* attitude error (mean, std, RMSE per axis: yaw, pitch, roll, degrees) of the single
  sources gyro-only, accelerometer/magnetometer-only, firmware-only, the fused
  complementary estimate and the EKF (``method="ekf"``, when ``tofmap.nav.ekf`` imports);
* velocity RMSE (m/s) and position RMSE, final error (m) and drift (final error as %
  of the ground-truth path length) for the complementary and the EKF estimate;
* for recordings with hold events (``yaw-holds``): mean and std of the attitude error
  over the holds only, against the study's target (|mean| < 1°, std < 0.5° per axis);
* whether the fused estimate beats every single source on every axis (RMSE);
* with ``--yaw-step DEG@SECONDS`` (seconds after the first navdata sample, or
  ``DEG@takeoff``: the simulation's take-off event, else the first non-zero ultrasonic
  altitude, else 1 s after the still period's start): that step added to the firmware
  yaw of each recording in memory, and the fused / EKF yaw RMSE with it against the
  same recording without it (target: within 0.5°), with the steps the pipeline reports.

Alignment (printed per recording and source): ground truth ≈ A · estimate · B, A
(world) and B (body ↔ marker, identity for simulated recordings) fitted **on each
source on its own** (``tofmap.evaluation.attitude.align``), so one source's error does
not leak into another's figures. Velocity and position use the A of their estimate
(fused complementary, EKF). Positions: estimate rotated by A and translated to match
the ground truth at the first common sample. Only times both cover are compared. Real (motion-capture) ground truth: the reader drops samples that
exactly repeat the previous pose (marker dropouts held by the exporter; counted in the
recording's findings).
"""
from __future__ import annotations

import argparse
import importlib
import math
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from tofmap.errors import TofmapError
from tofmap.evaluation.attitude import AttitudeError, align, attitude_error
from tofmap.evaluation.navigation import overlap, position_error
from tofmap.nav.config import NavConfig
from tofmap.nav.estimate import estimate_navigation
from tofmap.nav.inputs import NavResult
from tofmap.nav.filters import iir_lowpass, moving_average
from tofmap.read.navdata_text import NavData
from tofmap.read.recording import Recording, open_recording
from tofmap.trajectory import Trajectory
from tofmap.units import wrap_angle

REPO = Path(__file__).resolve().parent.parent
REAL_FLIGHT = REPO / ".." / "shared" / "data" / "ardrone2" / "getExpData7_24_8.mat"
SIM_SCENARIOS = ("workspace", "flight", "yaw-holds")
SIM_SEEDS = {"workspace": 1, "flight": 2, "yaw-holds": 3}
SOURCES = ("gyro", "accel_mag", "firmware", "fused")
SOURCE_NAMES = {"gyro": "gyro only", "accel_mag": "accel/mag only", "firmware": "firmware only",
                "fused": "fused (compl.)", "ekf": "EKF"}
AXES = ("yaw", "pitch", "roll")
NO_MAG = "n/a (no magnetometer)"
#: zero-phase low-pass (Hz) on the differentiated ground-truth position
GT_VELOCITY_CUTOFF_HZ = 5.0
#: the study's static-test targets (deg): |mean| below, std below, per axis
HOLD_MEAN_TARGET_DEG = 1.0
HOLD_STD_TARGET_DEG = 0.5


@dataclass
class Motion:
    vel_rmse: float                            # 3-D, m/s
    vel_rmse_xy: float                         # horizontal
    vel_rmse_z: float                          # vertical
    pos_rmse: float
    final: float
    path: float

    @property
    def drift_pct(self) -> float | None:
        return 100.0 * self.final / self.path if self.path > 0.05 else None


@dataclass
class Result:
    name: str
    kind: str                                  # "simulated" or "real"
    span: tuple[float, float]
    samples: int
    align: dict[str, tuple[Rotation, Rotation]]   # source → (A, B), each fitted on that source
    with_body_offset: bool
    has_mag: bool
    attitude: dict[str, AttitudeError] = field(default_factory=dict)
    holds: dict[str, AttitudeError] = field(default_factory=dict)
    hold_samples: int = 0
    motion: dict[str, Motion] = field(default_factory=dict)
    ekf_status: str = ""
    notes: list[str] = field(default_factory=list)
    gt_dropped: int = 0
    seconds: float = 0.0
    yaw_step: "StepCheck | None" = None


@dataclass
class StepCheck:
    """An injected firmware-yaw step and its effect: yaw RMSE (deg) without and with it."""

    deg: float
    at_s: float
    where: str
    rmse_without: dict[str, float]
    rmse_with: dict[str, float]
    reported: list[str]


#: the issue's target: fused yaw RMSE with an injected step within this of the step-free run (deg)
STEP_TARGET_DEG = 0.5


# ---------------------------------------------------------------- ekf availability
def ekf_status() -> tuple[bool, str]:
    try:
        mod = importlib.import_module("tofmap.nav.ekf")
    except Exception as exc:  # ImportError, or a module still being written that fails on import
        return False, f"EKF: not available (tofmap.nav.ekf does not import: {type(exc).__name__}: {exc})"
    if not hasattr(mod, "ekf_estimate"):
        return False, "EKF: not available (tofmap.nav.ekf has no ekf_estimate)"
    return True, "EKF: available (tofmap.nav.ekf imports; column run with NavConfig(method='ekf'))"


# ---------------------------------------------------------------- ground truth
def hold_windows(rec: Recording) -> list[tuple[float, float]]:
    events = rec.meta.get("simulation", {}).get("events_t", {})
    out = []
    k = 0
    while f"hold{k}_start" in events and f"hold{k}_end" in events:
        out.append((float(events[f"hold{k}_start"]), float(events[f"hold{k}_end"])))
        k += 1
    return out


# ---------------------------------------------------------------- evaluation
def truth_velocity(gt: Trajectory, t: np.ndarray) -> np.ndarray:
    """Ground-truth world velocity at ``t``: the (dropout-free) positions resampled on a
    uniform 200 Hz grid, central differences, zero-phase single-pole low-pass at
    ``GT_VELOCITY_CUTOFF_HZ``, interpolated to ``t``."""
    rate = 200.0
    grid = np.arange(t[0], t[-1] + 0.5 / rate, 1.0 / rate)
    grid = grid[grid <= gt.t[-1]]
    if len(grid) < 4:
        return np.zeros((len(t), 3))
    p = gt.interpolate(grid).positions
    v = iir_lowpass(np.gradient(p, grid, axis=0), GT_VELOCITY_CUTOFF_HZ, rate)
    return np.column_stack([np.interp(t, grid, v[:, k]) for k in range(3)])


def motion_error(res: NavResult, idx: np.ndarray, gt: Trajectory, g: Trajectory, a: Rotation) -> Motion:
    """Velocity and position of one estimate against the ground truth (``g`` is ``gt``
    sampled at the estimate's times ``idx``), the estimate rotated by A, positions
    relative to the first common sample (``tofmap.evaluation.navigation.position_error``)."""
    st = res.states
    v = st[["vx", "vy", "vz"]].to_numpy()[idx]
    dv = a.apply(v) - truth_velocity(gt, g.t)
    pos = position_error(st["t"].to_numpy()[idx], st[["x", "y", "z"]].to_numpy()[idx], gt, a)
    rms = lambda x: float(np.sqrt((x ** 2).sum(axis=1).mean()))  # noqa: E731
    return Motion(vel_rmse=rms(dv), vel_rmse_xy=rms(dv[:, :2]), vel_rmse_z=rms(dv[:, 2:]),
                  pos_rmse=pos["position_rmse_m"], final=pos["position_final_error_m"], path=pos["path_length_m"])


def parse_yaw_step(text: str) -> tuple[float, float | None]:
    """"DEG@SECONDS" or "DEG@takeoff" → (deg, seconds or None for the take-off)."""
    deg, sep, when = text.partition("@")
    try:
        value = float(deg)
        at = None if when.strip().lower() == "takeoff" else float(when)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected DEG@SECONDS or DEG@takeoff, e.g. 140@takeoff, got '{text}'")
    if not sep or not math.isfinite(value) or (at is not None and not (math.isfinite(at) and at >= 0)):
        raise argparse.ArgumentTypeError(f"expected DEG@SECONDS (seconds ≥ 0) or DEG@takeoff, got '{text}'")
    return value, at


def takeoff_time(rec: Recording) -> tuple[float, str]:
    """Seconds after the first navdata sample where the drone takes off, and how it was found."""
    table = rec.navdata.table
    t = table["t"].to_numpy()
    events = rec.meta.get("simulation", {}).get("events_t", {})
    if "takeoff" in events:
        return float(events["takeoff"] - t[0]), "take-off (the simulation's event)"
    if "altitude" in table and (table["altitude"] > 0).any() and table["altitude"].iloc[0] <= 0:
        return float(t[int(np.argmax(table["altitude"].to_numpy() > 0))] - t[0]), \
            "take-off (first non-zero ultrasonic altitude)"
    from tofmap.nav.calibration import detect_still
    try:
        start = detect_still(table, rec.navdata.rate_hz())[0] - t[0]
    except TofmapError:
        start = 0.0
    return float(start + 1.0), "no take-off: 1 s after the still period's start"


def with_yaw_step(rec: Recording, deg: float, at_s: float) -> NavData:
    """The recording's navdata with ``deg`` added to the firmware yaw from ``at_s`` (s after the first sample) on."""
    table = rec.navdata.table.copy()
    if "yaw" not in table or not table["yaw"].notna().any():
        raise SystemExit(f"{rec.path}: --yaw-step needs a firmware yaw column; this recording has none")
    t = table["t"].to_numpy()
    after = t >= t[0] + at_s
    table.loc[after, "yaw"] = wrap_angle(table.loc[after, "yaw"].to_numpy() + math.radians(deg))
    return replace(rec.navdata, table=table)


def yaw_rmse(res: NavResult, gt: Trajectory, simulated: bool) -> float:
    """Yaw RMSE (deg) of the result's attitude against ``gt``, aligned on itself."""
    t = res.states["t"].to_numpy()
    idx = np.flatnonzero(overlap(t, gt))
    g = gt.interpolate(t[idx])
    r = res.rotations()[idx]
    return float(attitude_error(r, g.rotations, *align(r, g.rotations, with_body_offset=not simulated)).rmse[0])


def evaluate(path: Path, name: str, ekf_ok: bool, plots: Path | None,
             yaw_step: tuple[float, float | None] | None = None) -> Result:
    t_start = time.perf_counter()
    rec = open_recording(path)
    if rec.navdata is None:
        raise SystemExit(f"{path}: no navdata")
    if rec.ground_truth is None:
        raise SystemExit(f"{path}: no ground truth")
    simulated = "simulation" in rec.meta
    kind = "simulated" if simulated else "real"
    gt = rec.ground_truth
    dropped = rec.report.count("optitrack", "poses repeating the previous one exactly (marker dropout held), dropped")
    nav = rec.navdata
    check = None
    if yaw_step is not None:
        deg, at = yaw_step
        if at is None:
            at, where = takeoff_time(rec)
        else:
            where = f"{at:g} s after the first sample"
        nav = with_yaw_step(rec, deg, at)
        methods = ["complementary"] + (["ekf"] if ekf_ok else [])
        without = {m: yaw_rmse(estimate_navigation(rec.navdata, NavConfig(method=m)), gt, simulated) for m in methods}
        check = StepCheck(deg, at, where, without, {}, [])
    res = estimate_navigation(nav, NavConfig())
    t = res.states["t"].to_numpy()
    idx = np.flatnonzero(overlap(t, gt))
    if len(idx) < 10:
        raise SystemExit(f"{path}: estimate and ground truth share fewer than 10 samples")
    g = gt.interpolate(t[idx])
    out = Result(name, kind, (float(t[idx[0]]), float(t[idx[-1]])), len(idx), {}, not simulated,
                 res.inputs.mag is not None, gt_dropped=dropped, yaw_step=check)
    out.notes += [f"complementary: {n}" for n in res.notes]
    rots = {k: res.sources[k][idx] for k in SOURCES if k in res.sources}
    missing = [k for k in SOURCES if k not in res.sources]
    if missing:
        out.notes.append(f"sources absent from this recording: {', '.join(missing)}")
    for k, r in rots.items():
        out.align[k] = align(r, g.rotations, with_body_offset=not simulated)
        out.attitude[k] = attitude_error(r, g.rotations, *out.align[k])
    out.motion["fused"] = motion_error(res, idx, gt, g, out.align["fused"][0])
    if check is not None:
        check.rmse_with["complementary"] = float(out.attitude["fused"].rmse[0])
        check.reported = [n for n in res.notes if "step" in n]

    ekf_res = None
    ekf_idx = None
    ekf_g = None
    if not ekf_ok:
        out.ekf_status = "not available"
    else:
        try:
            ekf_res = estimate_navigation(nav, NavConfig(method="ekf"))
            te = ekf_res.states["t"].to_numpy()
            ekf_idx = np.flatnonzero(overlap(te, gt))
            ekf_g = g if np.array_equal(te[ekf_idx], t[idx]) else gt.interpolate(te[ekf_idx])
            r_ekf = ekf_res.rotations()[ekf_idx]
            out.align["ekf"] = align(r_ekf, ekf_g.rotations, with_body_offset=not simulated)
            out.attitude["ekf"] = attitude_error(r_ekf, ekf_g.rotations, *out.align["ekf"])
            out.motion["ekf"] = motion_error(ekf_res, ekf_idx, gt, ekf_g, out.align["ekf"][0])
            out.notes += [n if n.startswith("EKF") else f"ekf: {n}" for n in ekf_res.notes
                          if f"complementary: {n}" not in out.notes]
            if check is not None:
                check.rmse_with["ekf"] = float(out.attitude["ekf"].rmse[0])
            out.ekf_status = "ok"
        except Exception as exc:  # the EKF is work in progress: report, do not abort the benchmark
            out.ekf_status = f"failed ({type(exc).__name__}: {exc})"
            out.notes.append("EKF traceback tail: " + traceback.format_exc().strip().splitlines()[-1])
            ekf_res = None

    holds = hold_windows(rec)
    if holds:
        tt = t[idx]
        in_hold = np.zeros(len(tt), dtype=bool)
        for h0, h1 in holds:
            in_hold |= (tt >= h0) & (tt <= h1)
        out.hold_samples = int(in_hold.sum())
        sel = np.flatnonzero(in_hold)
        gh = g.rotations[sel]
        for k, r in rots.items():
            out.holds[k] = attitude_error(r[sel], gh, *out.align[k])
        if "ekf" in out.attitude and ekf_g is not None:
            te = ekf_res.states["t"].to_numpy()[ekf_idx]
            sel_e = np.flatnonzero(np.any([(te >= h0) & (te <= h1) for h0, h1 in holds], axis=0))
            out.holds["ekf"] = attitude_error(ekf_res.rotations()[ekf_idx][sel_e], ekf_g.rotations[sel_e],
                                              *out.align["ekf"])

    if plots is not None:
        make_plots(plots, name, rec, res, idx, g, out.align, ekf_res, ekf_idx, ekf_g)
    out.seconds = time.perf_counter() - t_start
    return out


# ---------------------------------------------------------------- plots
def file_label(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name).strip("_")


def make_plots(folder: Path, name: str, rec: Recording, res: NavResult, idx: np.ndarray, g: Trajectory,
               aligns: dict[str, tuple[Rotation, Rotation]], ekf_res: NavResult | None, ekf_idx, ekf_g) -> list[Path]:
    from tofmap.nav import plots

    folder.mkdir(parents=True, exist_ok=True)
    stem = file_label(name)
    t = res.states["t"].to_numpy()
    written = []
    step = max(1, len(idx) // 6000)       # plotting resolution: ~6000 points a curve
    sub = idx[::step]
    gsub = np.arange(0, len(idx), step)
    inp = res.inputs
    if inp.firmware is not None:
        # a 6 s stretch from the middle of the compared span; firmware roll after outlier replacement
        mid = t[idx[len(idx) // 2]]
        win = np.flatnonzero((inp.t >= mid - 3.0) & (inp.t <= mid + 3.0))
        roll = inp.firmware[win, 0]
        w = 20
        filtered = {f"moving average, {w} samples (zero-phase)": moving_average(roll, w),
                    "IIR low-pass 2 Hz (zero-phase)": iir_lowpass(roll, 2.0, inp.rate_hz)}
        written.append(plots.plot_filter_before_after(
            inp.t[win], roll, filtered, "firmware roll", folder / f"{stem}_filter.png",
            title=f"{name}: firmware roll (outliers replaced) vs filtered, {inp.rate_hz:.0f} Hz"))
    sources = {k: res.sources[k][sub] for k in SOURCES if k in res.sources}
    if ekf_res is not None and ekf_g is not None and np.array_equal(ekf_res.states["t"].to_numpy()[ekf_idx], t[idx]):
        sources["ekf"] = ekf_res.rotations()[ekf_idx][gsub]
    sources = {k: aligns[k][0] * r * aligns[k][1] for k, r in sources.items()}  # each on its own alignment
    written.append(plots.plot_attitude_vs_truth(
        t[sub], sources, g.rotations[gsub], folder / f"{stem}_attitude.png",
        title=f"{name}: attitude vs ground truth (each source aligned on its own: truth ≈ A·est·B)"))
    a = aligns["fused"][0]
    p = res.states[["x", "y", "z"]].to_numpy()[idx]
    p_est = a.apply(p - p[0]) + g.positions[0]
    extra = {}
    if ekf_res is not None and ekf_g is not None and np.array_equal(ekf_res.states["t"].to_numpy()[ekf_idx], t[idx]):
        pe = ekf_res.states[["x", "y", "z"]].to_numpy()[ekf_idx]
        extra["EKF"] = (aligns["ekf"][0].apply(pe - pe[0]) + g.positions[0])[gsub]
    written.append(plots.plot_position_vs_truth(
        t[sub], p_est[gsub], g.positions[gsub], folder / f"{stem}_position.png",
        title=f"{name}: position vs ground truth (estimate rotated by its A, matched at the first sample)",
        label="fused (complementary)", estimates=extra))
    return written


# ---------------------------------------------------------------- output
def f2(x: float) -> str:
    return f"{x:+.2f}"


def f2u(x: float) -> str:
    return f"{x:.2f}"


def attitude_rows(r: Result) -> list[list[str]]:
    rows = []
    for k in (*SOURCES, "ekf"):
        if k not in r.attitude:
            if k == "ekf":
                rows.append([r.name, SOURCE_NAMES[k], *(["—"] * 9), f"EKF: {r.ekf_status}"])
            continue
        e = r.attitude[k]
        cells = []
        for j, ax in enumerate(AXES):
            if k == "accel_mag" and ax == "yaw" and not r.has_mag:
                cells += [NO_MAG, "", ""]
            else:
                cells += [f2(e.mean[j]), f2u(e.std[j]), f2u(e.rmse[j])]
        rows.append([r.name, SOURCE_NAMES[k], *cells, str(e.samples)])
    return rows


ATT_HEAD = ["recording", "source", "yaw mean", "yaw std", "yaw RMSE", "pitch mean", "pitch std", "pitch RMSE",
            "roll mean", "roll std", "roll RMSE", "samples"]


def motion_rows(r: Result) -> list[list[str]]:
    rows = []
    for k in ("fused", "ekf"):
        if k not in r.motion:
            rows.append([r.name, SOURCE_NAMES[k], "—", "—", "—", "—", "—", "—", f"EKF: {r.ekf_status}"])
            continue
        m = r.motion[k]
        drift = f"{m.drift_pct:.1f} %" if m.drift_pct is not None else f"n/a (path {m.path:.2f} m)"
        rows.append([r.name, SOURCE_NAMES[k], f"{m.vel_rmse:.3f}", f"{m.vel_rmse_xy:.3f}", f"{m.vel_rmse_z:.3f}",
                     f"{m.pos_rmse:.3f}", f"{m.final:.3f}",
                     f"{m.path:.2f}", drift])
    return rows


MOT_HEAD = ["recording", "estimate", "vel RMSE [m/s]", "vel xy", "vel z", "pos RMSE [m]", "final err [m]", "GT path [m]", "drift"]


def hold_rows(r: Result) -> list[list[str]]:
    rows = []
    for k in (*SOURCES, "ekf"):
        if k not in r.holds:
            continue
        e = r.holds[k]
        met = bool(np.all(np.abs(e.mean) < HOLD_MEAN_TARGET_DEG) and np.all(e.std < HOLD_STD_TARGET_DEG))
        cells = []
        for j, ax in enumerate(AXES):
            if k == "accel_mag" and ax == "yaw" and not r.has_mag:
                cells += [NO_MAG, ""]
            else:
                cells += [f2(e.mean[j]), f2u(e.std[j])]
        rows.append([r.name, SOURCE_NAMES[k], *cells, "yes" if met else "no"])
    return rows


HOLD_HEAD = ["recording", "source", "yaw mean", "yaw std", "pitch mean", "pitch std", "roll mean", "roll std",
             "target met"]


def beats(r: Result) -> tuple[bool, list[str]]:
    """Fused RMSE below every single source's, per axis (accel/mag yaw skipped without a magnetometer)."""
    fails = []
    fused = r.attitude.get("fused")
    if fused is None:
        return False, ["no fused estimate"]
    for k in ("gyro", "accel_mag", "firmware"):
        if k not in r.attitude:
            continue
        for j, ax in enumerate(AXES):
            if k == "accel_mag" and ax == "yaw" and not r.has_mag:
                continue
            if not fused.rmse[j] < r.attitude[k].rmse[j]:
                fails.append(f"{ax}: fused {fused.rmse[j]:.3f}° ≥ {SOURCE_NAMES[k]} {r.attitude[k].rmse[j]:.3f}°")
    return not fails, fails


def text_table(head: list[str], rows: list[list[str]]) -> str:
    width = [max(len(str(x)) for x in col) for col in zip(head, *rows)]
    line = lambda cells: "  ".join(str(c).rjust(w) if i > 1 else str(c).ljust(w)  # noqa: E731
                                   for i, (c, w) in enumerate(zip(cells, width))).rstrip()
    return "\n".join([line(head), line(["-" * w for w in width]), *(line(r) for r in rows)])


def md_table(head: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "|".join("---" if i < 2 else "---:" for i in range(len(head))) + "|"]
    out += ["| " + " | ".join(c if c != "" else "″" for c in row) + " |" for row in rows]
    return "\n".join(out)


def euler3(r: Rotation) -> str:
    e = r.as_euler("ZYX", degrees=True)
    return f"({e[0]:.2f}, {e[1]:.2f}, {e[2]:.2f})°"


def describe(r: Result) -> list[str]:
    lines = [f"[{r.name}] {r.kind}; compared {r.samples} samples over {r.span[1] - r.span[0]:.1f} s "
             f"(times both cover); evaluated in {r.seconds:.1f} s"]
    lines.append(f"  alignment: truth ≈ A·est·B fitted on each source on its own, with_body_offset={r.with_body_offset}; "
                 "A (yaw, pitch, roll)" + (", B" if r.with_body_offset else " (B = identity)") + ":")
    for k in (*SOURCES, "ekf"):
        if k in r.align:
            a, b = r.align[k]
            lines.append(f"    {SOURCE_NAMES[k]:15s} A = {euler3(a)}" + (f", B = {euler3(b)}" if r.with_body_offset else ""))
    lines.append("  position: estimate rotated by its own A and translated to match the ground truth at the first "
                 "common sample" + ("" if r.kind == "simulated" else " (marker ↔ body lever arm not modelled)"))
    if r.yaw_step is not None:
        c = r.yaw_step
        lines.append(f"  injected firmware-yaw step {c.deg:+g}° at t = {c.at_s:.2f} s ({c.where}); yaw RMSE without → with:")
        for m, label in (("complementary", "fused (compl.)"), ("ekf", "EKF")):
            if m in c.rmse_with:
                d = c.rmse_with[m] - c.rmse_without[m]
                lines.append(f"    {label:15s} {c.rmse_without[m]:.3f}° → {c.rmse_with[m]:.3f}° (Δ {d:+.3f}°; target "
                             f"|Δ| ≤ {STEP_TARGET_DEG}°: " + ("MET" if abs(d) <= STEP_TARGET_DEG else "NOT met") + ")")
        lines.append("    reported: " + ("; ".join(c.reported) if c.reported else "no step"))
    if r.gt_dropped:
        lines.append(f"  ground truth: {r.gt_dropped} samples repeating the previous pose (tracking dropouts) dropped")
    if not r.has_mag:
        lines.append(f"  no magnetometer: accel/mag yaw is the firmware yaw (fallback) → yaw {NO_MAG}")
    ok, fails = beats(r)
    lines.append("  fused beats every single source on every axis (RMSE): " + ("yes" if ok else "NO — " + "; ".join(fails)))
    if r.holds:
        e = r.holds.get("fused")
        met = bool(np.all(np.abs(e.mean) < HOLD_MEAN_TARGET_DEG) and np.all(e.std < HOLD_STD_TARGET_DEG))
        lines.append(f"  static test (holds only, {r.hold_samples} samples): fused mean "
                     f"(yaw, pitch, roll) = ({e.mean[0]:+.2f}, {e.mean[1]:+.2f}, {e.mean[2]:+.2f})°, std = "
                     f"({e.std[0]:.2f}, {e.std[1]:.2f}, {e.std[2]:.2f})°; study target |mean| < "
                     f"{HOLD_MEAN_TARGET_DEG}° and std < {HOLD_STD_TARGET_DEG}° per axis: "
                     + ("MET" if met else "NOT met") + " (the study reached 7° and 1°)")
        if "ekf" in r.holds:
            e = r.holds["ekf"]
            met = bool(np.all(np.abs(e.mean) < HOLD_MEAN_TARGET_DEG) and np.all(e.std < HOLD_STD_TARGET_DEG))
            lines.append(f"  static test, EKF: mean ({e.mean[0]:+.2f}, {e.mean[1]:+.2f}, {e.mean[2]:+.2f})°, std "
                         f"({e.std[0]:.2f}, {e.std[1]:.2f}, {e.std[2]:.2f})°: " + ("MET" if met else "NOT met"))
    lines.append(f"  EKF: {r.ekf_status}")
    lines += [f"  note: {n}" for n in r.notes]
    return lines


# ---------------------------------------------------------------- main
def default_set(sim_dir: Path, seed_base: int | None) -> list[tuple[str, Path]]:
    from tofmap.sim import simulate

    out = []
    for sc in SIM_SCENARIOS:
        seed = SIM_SEEDS[sc] if seed_base is None else seed_base
        folder = sim_dir / f"{sc}-seed{seed}"
        t0 = time.perf_counter()
        if (folder / "recording.toml").exists():
            print(f"simulated '{sc}' seed {seed}: reusing {folder}", flush=True)
        else:
            simulate(sc, folder, seed=seed)
            print(f"simulated '{sc}' seed {seed} (still_s 30, all frames) in {time.perf_counter() - t0:.1f} s "
                  f"→ {folder}", flush=True)
        out.append((f"sim {sc}", folder))
    real = REAL_FLIGHT.resolve()
    if real.exists():
        out.append(("real AR.Drone 2.0", real))
    else:
        print(f"skipping the real AR.Drone 2.0 flight: {REAL_FLIGHT} does not exist", flush=True)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("recordings", nargs="*", type=Path, help="recordings with ground truth (replace the default set)")
    ap.add_argument("--markdown", action="store_true", help="also print the tables as markdown")
    ap.add_argument("--plots", type=Path, metavar="DIR", help="write PNG figures per recording into DIR")
    ap.add_argument("--seed", type=int, default=None,
                    help=f"one seed for all simulated recordings (default per scenario: {SIM_SEEDS})")
    ap.add_argument("--sim-dir", type=Path, metavar="DIR",
                    help="simulate into (or reuse from) DIR instead of a temporary folder")
    ap.add_argument("--yaw-step", type=parse_yaw_step, metavar="DEG@SECONDS",
                    help="add DEG to the firmware yaw from SECONDS after the first navdata sample on ('takeoff': "
                         "at the take-off) in memory, and compare the yaw RMSE with the step-free run")
    args = ap.parse_args(argv)
    t_all = time.perf_counter()
    ekf_ok, ekf_msg = ekf_status()
    print(ekf_msg, flush=True)
    with tempfile.TemporaryDirectory(prefix="tofmap-navbench-") as tmp:
        if args.recordings:
            todo = [(p.name, p) for p in args.recordings]
        else:
            todo = default_set(args.sim_dir or Path(tmp), args.seed)
        results = []
        for name, path in todo:
            results.append(evaluate(path, name, ekf_ok, args.plots, args.yaw_step))
            if args.plots:
                print(f"plots for {name} → {args.plots}/{file_label(name)}_*.png", flush=True)
    print()
    for r in results:
        print("\n".join(describe(r)))
        print()
    att = [row for r in results for row in attitude_rows(r)]
    mot = [row for r in results for row in motion_rows(r)]
    hol = [row for r in results for row in hold_rows(r)]
    print("Attitude error vs ground truth (degrees; mean, std, RMSE per axis)")
    print(text_table(ATT_HEAD, att))
    print("\nVelocity and position vs ground truth (drift = final error / ground-truth path length)")
    print(text_table(MOT_HEAD, mot))
    if hol:
        print(f"\nStatic test, hold segments only (degrees; target |mean| < {HOLD_MEAN_TARGET_DEG}°, "
              f"std < {HOLD_STD_TARGET_DEG}° per axis)")
        print(text_table(HOLD_HEAD, hol))
    if args.markdown:
        print("\n### Attitude error (degrees)\n")
        print(md_table(ATT_HEAD, att))
        print("\n### Velocity and position\n")
        print(md_table(MOT_HEAD, mot))
        if hol:
            print("\n### Static test: hold segments only (degrees)\n")
            print(md_table(HOLD_HEAD, hol))
    print(f"\ntotal runtime {time.perf_counter() - t_all:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
