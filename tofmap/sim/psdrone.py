"""Simulated navdata in the exact layout of the study's ps_drone logger (docs/recording.md,
"ps_drone"): its header, firmware attitude in the SDK's sense (pitch nose-up, yaw
clockwise positive), demo altitude in cm (0 while landed), velocities in mm/s in the
SDK's axes, ultrasonic altitudes in mm, raw magnetometer counts, raw accelerometer
counts (2048 + 512 per g) and raw gyro counts (16.4 per °/s plus a bias of 10–40
counts), with the logger's quirks: a first row whose raw fields are 0, rows repeating
the previous one with a new timestamp, gaps up to 0.4 s and timestamps written with a
varying number of decimals.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from tofmap.atomic import atomic_path
from tofmap.errors import TofmapError
from tofmap.read.navdata_profile import PSDRONE_HEADER
from tofmap.sim import scenes, sensors
from tofmap.sim.config import SimConfig
from tofmap.sim.motion import LANDED, build_motion
from tofmap.units import STANDARD_GRAVITY, wrap_angle

#: the logger's sample rate (Hz) and the raw-count constants of the AR.Drone 2.0 IMU
PSDRONE_RATE_HZ = 197.0
ACCEL_OFFSET_COUNTS = 2048
ACCEL_COUNTS_PER_G = 512
GYRO_COUNTS_PER_DEG_S = 16.4
#: magnetometer counts are simulated at this sensitivity (µT per count), body axes
MAG_UT_PER_COUNT = 0.3
RAW_FIELDS = ("Mx", "My", "Mz", "alt_vision", "alt_raw", "Ax", "Ay", "Az", "Wx", "Wy", "Wz")
#: the scenarios a navdata-only ps_drone log can be simulated for, and their scenes
SCENES = {"workspace": scenes.room, "flight": scenes.room, "wiggle": scenes.room, "yaw-holds": scenes.room}


@dataclass(frozen=True)
class PsdroneQuirks:
    """What the logger does to its output: the all-zero first raw row, the chance of a
    sample repeating the previous one, gaps (count and length range, s) and the gyro
    bias drawn per axis (counts)."""

    zero_first_row: bool = True
    repeat_prob: float = 0.01
    gaps: int = 3
    gap_s: tuple[float, float] = (0.1, 0.4)
    gyro_bias_counts: tuple[float, float] = (10.0, 40.0)


@dataclass
class PsdroneLog:
    """A written log: ``samples`` the SI values of its real samples as a correct reader
    gives them (the rows the quirks added are not among them), ``repeated_lines`` and
    ``zero_lines`` the file lines of the quirk rows, ``gyro_bias_counts`` per axis."""

    path: Path
    samples: pd.DataFrame
    repeated_lines: list[int]
    zero_lines: list[int]
    gaps: int
    gyro_bias_counts: list[float]


def _time_text(t: float) -> str:
    """A Unix time as Python's str(time.time()) writes it: as many decimals as needed."""
    return repr(round(float(t), 6))


def write_psdrone_log(path: str | Path, table: pd.DataFrame, rng: np.random.Generator,
                      quirks: PsdroneQuirks = PsdroneQuirks()) -> PsdroneLog:
    """Write the SI navdata ``table`` (columns of tofmap.sim.sensors) as a ps_drone log
    at ``path`` (atomic) with ``quirks``."""
    n = len(table)
    keep = np.ones(n, dtype=bool)
    rate = 1.0 / float(np.median(np.diff(table["t"])))
    for _ in range(quirks.gaps):
        start = int(rng.integers(n // 5, max(n // 5 + 1, n - int(rate))))
        keep[start:start + int(rng.uniform(*quirks.gap_s) * rate)] = False
    tab = table[keep].reset_index(drop=True)
    deg = np.degrees
    landed = tab["state"].to_numpy() == LANDED
    bias = rng.uniform(*quirks.gyro_bias_counts, 3)
    cols = {
        "pitch": np.round(-deg(tab["pitch"]), 3), "roll": np.round(deg(tab["roll"]), 3),
        "yaw": np.round(-deg(tab["yaw"]), 3),
        "demo_alt": np.where(landed, 0, np.maximum(np.round(tab["altitude"] * 100), 1)).astype(int),
        "Vx": np.round(tab["vx"] * 1e3, 3) + 0.0, "Vy": np.round(-tab["vy"] * 1e3, 3) + 0.0, "Vz": np.round(-tab["vz"] * 1e3, 3) + 0.0,
    }
    for axis in "xyz":
        cols[f"M{axis}"] = np.round(tab[f"m{axis}"] * 1e6 / MAG_UT_PER_COUNT).astype(int)
    cols["alt_vision"] = np.round(tab["altitude"] * 1e3).astype(int)
    cols["alt_raw"] = cols["alt_vision"].copy()
    for k, axis in enumerate("xyz"):
        cols[f"A{axis}"] = np.round(ACCEL_OFFSET_COUNTS + ACCEL_COUNTS_PER_G * tab[f"a{axis}"]
                                    / STANDARD_GRAVITY).astype(int)
        cols[f"W{axis}"] = np.round(GYRO_COUNTS_PER_DEG_S * deg(tab[f"g{axis}"]) + bias[k]).astype(int)
    out = pd.DataFrame(cols)[PSDRONE_HEADER.split(":")[1:]]
    t = np.round(tab["t"].to_numpy(), 6)
    samples = _as_read(t, out)
    real = np.ones(len(out), dtype=bool)
    repeated = np.flatnonzero(rng.random(len(out)) < quirks.repeat_prob)
    repeated = repeated[repeated >= 2]
    repeated = repeated[np.diff(np.concatenate([[-2], repeated])) > 1]   # never two in a row
    text = pd.DataFrame({c: out[c].astype(str).to_numpy() for c in out})
    for c in text:
        v = text[c].to_numpy().copy()
        v[repeated] = v[repeated - 1]
        text[c] = v
    real[repeated] = False
    rows = [_time_text(tk) + ":" + ":".join(row) for tk, row in zip(t, text.itertuples(index=False))]
    zero_lines = []
    if quirks.zero_first_row:
        first = [("0" if c in RAW_FIELDS else text[c].iloc[0]) for c in text]
        rows.insert(0, _time_text(t[0] - 1.0 / rate) + ":" + ":".join(first))
        zero_lines = [2]
    shift = 2 + len(zero_lines)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(PSDRONE_HEADER + "\n" + "\n".join(rows) + "\n")
    return PsdroneLog(Path(path), samples[real].reset_index(drop=True), [int(k) + shift for k in repeated],
                      zero_lines, quirks.gaps, bias.tolist())


def _as_read(t: np.ndarray, f: pd.DataFrame) -> pd.DataFrame:
    """The SI values of the logged fields, by the documented constants (the reference
    a ps_drone reader must reproduce): tofmap's standard columns of tofmap.sim.sensors."""
    rad = np.radians
    out = {"t": t, "state": np.where(f["demo_alt"] > 0, 3, 2),
           "roll": rad(f["roll"]), "pitch": rad(-f["pitch"]), "yaw": wrap_angle(rad(-f["yaw"]))}
    for axis in "xyz":
        out[f"a{axis}"] = (f[f"A{axis}"] - ACCEL_OFFSET_COUNTS) / ACCEL_COUNTS_PER_G * STANDARD_GRAVITY
    for axis in "xyz":
        out[f"g{axis}"] = rad(f[f"W{axis}"] / GYRO_COUNTS_PER_DEG_S)
    out.update(vx=f["Vx"] * 1e-3, vy=-f["Vy"] * 1e-3, vz=-f["Vz"] * 1e-3, altitude=f["alt_raw"] * 1e-3)
    return pd.DataFrame(out)


def simulate_psdrone_log(path: str | Path, scenario: str = "wiggle", seed: int = 0, still_s: float = 10.0,
                         duration_s: float | None = None, config: SimConfig | None = None,
                         quirks: PsdroneQuirks = PsdroneQuirks()) -> tuple[PsdroneLog, dict]:
    """A navdata-only recording: ``scenario``'s navdata at PSDRONE_RATE_HZ written as a
    ps_drone log. Returns the log and what was injected, with ``gyro_counts_per_deg_s``:
    the true counts per °/s of true body rate, per axis (16.4 × the simulated gyro's
    scale factor)."""
    if scenario not in SCENES:
        raise TofmapError(f"a ps_drone log is simulated for {', '.join(SCENES)}, not '{scenario}'")
    cfg = config or SimConfig()
    cfg = replace(cfg, clock=replace(cfg.clock, navdata_rate_hz=PSDRONE_RATE_HZ))
    motion = build_motion(scenario, still_s)
    duration = motion.duration_s if duration_s is None else min(duration_s, motion.duration_s)
    nav = sensors.synthesize(motion, SCENES[scenario](), cfg, np.random.default_rng([seed, 0]), duration)
    log = write_psdrone_log(path, nav.table, np.random.default_rng([seed, 3]), quirks)
    injected = dict(nav.injected, gyro_counts_per_deg_s=[GYRO_COUNTS_PER_DEG_S * s for s in
                                                         nav.injected["gyro_scale"]])
    return log, injected
