"""Fitting the complementary weights (x, w_tilt, w_yaw) and the magnetometer's
hard-iron offset to holds of known attitude, as the study's AHRS test: the rig
held still at known roll, pitch and yaw (e.g. yaw 0°, 90°, 180°, 270°).

The known yaws may be relative: a constant heading offset between the holds' frame
and the estimate's world frame is removed before errors are taken.
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial.transform import Rotation

from tofmap.errors import TofmapError
from tofmap.nav import attitude as att
from tofmap.nav.calibration import Calibration, fit_hard_iron
from tofmap.nav.config import NavConfig
from tofmap.nav.complementary import complementary_estimate
from tofmap.nav.inputs import prepare
from tofmap.read.navdata_text import NavData

X_GRID = (0.0002, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02)
W_GRID = tuple(np.round(np.linspace(0.0, 1.0, 11), 2))


@dataclass
class Hold:
    """A stretch [start_s, end_s] (s from the recording's first sample) of known attitude (rad)."""

    start_s: float
    end_s: float
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0

    @classmethod
    def parse(cls, spec: str) -> "Hold":
        """``START:END:YAW`` or ``START:END:ROLL:PITCH:YAW`` — seconds and degrees."""
        try:
            v = [float(p) for p in spec.split(":")]
        except ValueError:
            raise TofmapError(f"hold '{spec}': expected numbers START:END:YAW or START:END:ROLL:PITCH:YAW") from None
        if len(v) == 3:
            v = [v[0], v[1], 0.0, 0.0, v[2]]
        if len(v) != 5 or not v[1] > v[0]:
            raise TofmapError(f"hold '{spec}': expected START:END:YAW or START:END:ROLL:PITCH:YAW with END > START")
        return cls(v[0], v[1], *np.radians(v[2:]).tolist())


def _hold_mask_and_truth(t: np.ndarray, holds: list[Hold]) -> tuple[np.ndarray, Rotation]:
    mask = np.zeros(len(t), dtype=bool)
    euler = np.zeros((len(t), 3))
    t0 = t[0]
    for h in holds:
        sel = (t - t0 >= h.start_s) & (t - t0 <= h.end_s)
        if not sel.any():
            raise TofmapError(f"hold {h.start_s:g}–{h.end_s:g} s lies outside the recording "
                              f"(0–{t[-1] - t0:.1f} s)")
        mask |= sel
        euler[sel] = [h.yaw, h.pitch, h.roll]
    return mask, Rotation.from_euler("ZYX", euler[mask])


def hold_errors(est: Rotation, truth: Rotation) -> np.ndarray:
    """(N, 3) yaw, pitch, roll errors (rad) after removing one constant heading offset."""
    e = (truth.inv() * est).as_euler("ZYX")
    offset = np.angle(np.mean(np.exp(1j * e[:, 0])))
    aligned = Rotation.from_euler("z", -offset) * est
    return (truth.inv() * aligned).as_euler("ZYX")


def fit_to_holds(nav: NavData, holds: list[Hold], calibration: Calibration | None = None,
                 config: NavConfig | None = None) -> Calibration:
    """Fit the hard-iron offset (when there is a magnetometer and the holds span ≥ 60° of
    yaw), then x, and then w_tilt and w_yaw, minimising the RMS attitude error over the
    hold samples. Returns the calibration with those fields set."""
    cfg = replace(config or NavConfig(), method="complementary")
    # a given calibration (e.g. from --still) is kept as it is, not replaced by an auto-detected one
    cfg = replace(cfg, calibrate_from_still=calibration is None)
    inp = prepare(nav, replace(cfg, w_tilt=1.0, w_yaw=1.0), calibration)
    cal = inp.calibration
    if cal is None:
        raise TofmapError("fitting needs a still calibration: the recording must start still", path=nav.path)
    mask, truth = _hold_mask_and_truth(inp.t, holds)
    if inp.mag is not None:
        offset = fit_hard_iron(inp.mag[mask], truth)  # what is left after any offset already removed
        if offset is not None:
            before = np.asarray(cal.mag_hard_iron) if cal.mag_hard_iron is not None else np.zeros(3)
            cal.mag_hard_iron = (before + offset).tolist()
            inp = prepare(nav, cfg, cal)
    best = None
    for x in X_GRID:
        res = complementary_estimate(_fresh_notes(inp), replace(cfg, complementary_x=x, w_tilt=1.0, w_yaw=1.0))
        err = hold_errors(res.sources["fused"][mask], truth)
        score = float(np.sqrt((err ** 2).mean()))
        if best is None or score < best[0]:
            best = (score, x, res)
    _, x, res = best
    imu = res.sources["fused"][mask]
    w_tilt = w_yaw = 1.0
    score = best[0]
    if "firmware" in res.sources:
        every = slice(None, None, max(1, int(inp.rate_hz // 20)))  # 20 Hz is plenty for the weight grid
        fw, imu, truth = res.sources["firmware"][mask][every], imu[every], truth[every]
        best_w = None
        for wt in W_GRID:
            for wy in W_GRID:
                err = hold_errors(att.blend_tilt_yaw(fw, imu, wt, wy), truth)
                s = float(np.sqrt((err ** 2).mean()))
                if best_w is None or s < best_w[0]:
                    best_w = (s, wt, wy)
        score, w_tilt, w_yaw = best_w
    cal.complementary_x, cal.w_tilt, cal.w_yaw = float(x), float(w_tilt), float(w_yaw)
    cal.fit_rmse_deg = float(np.degrees(score))
    return cal


def _fresh_notes(inp):
    """A shallow copy whose notes list is fresh (each trial run appends its own notes)."""
    return replace(inp, notes=list(inp.notes))
