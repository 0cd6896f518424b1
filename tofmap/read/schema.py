"""The schemas of tofmap's TOML inputs: ``recording.toml`` (its sections, each section's
keys, each key's type and range; docs/recording.md states the same table), checked once
when a recording is opened, and ``calib.toml`` (written by ``tofmap calibrate``).
Unknown sections and keys are errors that suggest the closest known name."""
from __future__ import annotations

import difflib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from tofmap.errors import TofmapError


@dataclass(frozen=True)
class Rule:
    """What a valid value is: ``expected`` says it in words, ``valid`` tests it."""

    expected: str
    valid: Callable[[object], bool]


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _numbers(v, sizes: tuple[int, ...]) -> bool:
    return isinstance(v, list) and len(v) in sizes and all(_is_finite(x) for x in v)


def _rigid(v) -> bool:
    if not (isinstance(v, list) and len(v) == 4 and all(_numbers(row, (4,)) for row in v)):
        return False
    T = np.asarray(v, dtype=float)
    R = T[:3, :3]
    return bool(np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.isclose(np.linalg.det(R), 1.0, atol=1e-6)
                and np.allclose(T[3], [0, 0, 0, 1]))


TEXT = Rule("text", lambda v: isinstance(v, str))
TABLE = Rule("a table", lambda v: isinstance(v, dict))
FILE = Rule("a file name, relative to the recording folder", lambda v: isinstance(v, str) and v.strip() != "")
INTEGER = Rule("an integer", _is_int)
POSITIVE_INTEGER = Rule("a positive integer", lambda v: _is_int(v) and v > 0)
FINITE = Rule("a finite number", _is_finite)
POSITIVE = Rule("a finite number > 0", lambda v: _is_finite(v) and v > 0)
NON_NEGATIVE = Rule("a finite number >= 0", lambda v: _is_finite(v) and v >= 0)
FINITE_LIST = Rule("a list of finite numbers", lambda v: isinstance(v, list) and all(_is_finite(x) for x in v))
VECTOR3 = Rule("3 finite numbers", lambda v: _numbers(v, (3,)))
RANGE_M = Rule("two numbers [near, far] in metres with 0 <= near < far",
               lambda v: _numbers(v, (2,)) and 0 <= v[0] < v[1])
FOV_DEG = Rule("two numbers [horizontal, vertical] in degrees, each in (0, 180)",
               lambda v: _numbers(v, (2,)) and all(0 < x < 180 for x in v))
DISTORTION = Rule("4 or 5 finite numbers [k1, k2, p1, p2, k3]", lambda v: _numbers(v, (4, 5)))
INTERVALS = Rule("a list of [start, end] pairs of finite numbers",
                 lambda v: isinstance(v, list) and all(_numbers(p, (2,)) and p[0] <= p[1] for p in v))
INDICES = Rule("a list of integers >= 0", lambda v: isinstance(v, list) and all(_is_int(x) and x >= 0 for x in v))
RIGID = Rule("a 4×4 rigid transform (orthonormal rotation with determinant +1, last row 0 0 0 1)", _rigid)

#: recording.toml: section -> key -> rule. Every section and key is optional.
RECORDING_SCHEMA: dict[str, dict[str, Rule]] = {
    "recording": {"name": TEXT, "description": TEXT, "created_by": TEXT},
    "camera": {"model": TEXT, "width": POSITIVE_INTEGER, "height": POSITIVE_INTEGER, "fov_deg": FOV_DEG,
               "range_m": RANGE_M, "fps": POSITIVE, "T_body_camera": RIGID, "fx": POSITIVE, "fy": POSITIVE,
               "cx": FINITE, "cy": FINITE, "depth_scale": POSITIVE, "distortion": DISTORTION},
    "clock": {"camera_offset_s": FINITE, "notes": TEXT},
    "navdata": {"file": FILE},
    "ground_truth": {"file": FILE, "frame": TEXT, "clock": TEXT},
    # what the simulator injected (tofmap.sim.record); the tables inside are free-form
    "simulation": {"scenario": TEXT, "seed": INTEGER, "still_s": NON_NEGATIVE, "duration_s": NON_NEGATIVE,
                   "frames": INTEGER, "t0": FINITE, "scene": TEXT, "frame_time": TEXT, "camera_offset_s": FINITE,
                   "camera_jitter_s": NON_NEGATIVE, "navdata_jitter_s": NON_NEGATIVE, "events_t": TABLE,
                   "outliers": TABLE, "injected": TABLE, "config": TABLE},
    # how a hybrid was made of a real recording (tofmap.sim.replay)
    "replay": {"source": TEXT, "source_format": TEXT, "seed": INTEGER, "navdata": TEXT, "T_body_marker": RIGID,
               "mocap_to_scene_m": VECTOR3, "scene": TEXT, "scene_scale": POSITIVE, "furniture_removed": INTEGER,
               "frame_time": TEXT, "frames": INTEGER, "mocap_dropouts_s": INTERVALS,
               "frames_in_mocap_dropouts": INDICES, "camera": TABLE},
}


#: calib.toml (tofmap.nav.calibration.Calibration): top-level keys, and the keys of each
#: [sensors.NAME] table (SI units, body axes)
CALIBRATION_SCHEMA: dict[str, Rule] = {
    "still_start_s": FINITE, "still_end_s": FINITE, "rate_hz": POSITIVE, "sensors": TABLE,
    "suggested_cutoffs_hz": TABLE, "mag_hard_iron": VECTOR3, "complementary_x": FINITE, "w_tilt": FINITE,
    "w_yaw": FINITE, "fit_rmse_deg": NON_NEGATIVE,
    "gyro_scale": Rule("a table of axes x, y, z, each a table of finite numbers",
                       lambda v: isinstance(v, dict) and set(v) <= {"x", "y", "z"}
                       and all(isinstance(a, dict) and all(_is_finite(x) for x in a.values()) for a in v.values())),
}
SENSOR_SCHEMA: dict[str, Rule] = {
    "bias": VECTOR3, "noise_std": VECTOR3, "noise_density": VECTOR3, "bias_instability": VECTOR3,
    "allan_tau_min_s": VECTOR3, "noise_std_with_bursts": FINITE_LIST, "noise_density_with_bursts": FINITE_LIST,
    "range_seen": Rule("3 pairs [min, max] of finite numbers",
                       lambda v: isinstance(v, list) and len(v) == 3 and all(_numbers(p, (2,)) for p in v)),
}
CUTOFF_SCHEMA: dict[str, Rule] = {"attitude": POSITIVE, "velocity": POSITIVE}


def _closest(name: str, known) -> str:
    match = difflib.get_close_matches(name, list(known), n=1)
    return f" (did you mean '{match[0]}'?)" if match else f"; known: {', '.join(known)}"


def _show(v) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def check_table(table: dict, rules: dict[str, Rule], path: Path, section: str | None = None) -> None:
    """Check every key of ``table`` against ``rules``: an unknown key (with the closest
    known one) or a value breaking its rule is a TofmapError naming file and key."""
    where = f"[{section}] " if section else ""
    for key, value in table.items():
        if key not in rules:
            raise TofmapError(f"{where}unknown key '{key}'{_closest(key, rules)}", path=path)
        rule = rules[key]
        if not rule.valid(value):
            name = f"{section}.{key}" if section else key
            raise TofmapError(f"expected {rule.expected}, found {_show(value)}", path=path, field=name)


def check_recording_toml(meta: dict, path: Path) -> None:
    """Check parsed ``recording.toml`` against RECORDING_SCHEMA."""
    for section, table in meta.items():
        if section not in RECORDING_SCHEMA:
            what = "section" if isinstance(table, dict) else "top-level key"
            known = [f"[{s}]" for s in RECORDING_SCHEMA]
            match = difflib.get_close_matches(f"[{section}]", known, n=1)
            hint = f" (did you mean {match[0]}?)" if match else f"; known sections: {', '.join(known)}"
            raise TofmapError(f"unknown {what} '{section}'{hint}", path=path)
        if not isinstance(table, dict):
            raise TofmapError(f"'{section}' must be a section [{section}], found {_show(table)}", path=path)
        check_table(table, RECORDING_SCHEMA[section], path, section)


def check_calibration_toml(data: dict, path: Path, sensor_names: tuple[str, ...]) -> None:
    """Check parsed ``calib.toml`` against CALIBRATION_SCHEMA; ``sensor_names`` are the
    [sensors.NAME] tables it may hold."""
    check_table(data, CALIBRATION_SCHEMA, path)
    sensors = data.get("sensors", {})
    check_table(sensors, {name: TABLE for name in sensor_names}, path, "sensors")
    for name, table in sensors.items():
        check_table(table, SENSOR_SCHEMA, path, f"sensors.{name}")
    check_table(data.get("suggested_cutoffs_hz", {}), CUTOFF_SCHEMA, path, "suggested_cutoffs_hz")
