"""Accuracy of a planar trajectory against reference poses (ground truth or corrected).

RPE of consecutive-scan motion: for each pair (k, k+1), the error pose
E = (ref_k⁻¹ ref_{k+1})⁻¹ (est_k⁻¹ est_{k+1}); its translation norm (m) and |angle| (rad).
The end-point error is the last pose's error after aligning the first poses.
"""
from __future__ import annotations

import numpy as np

from tofmap.scan2d.scan import compose, relative
from tofmap.units import wrap_angle


def consecutive_errors(estimate: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Translation (m) and rotation (rad, absolute) errors of each consecutive motion."""
    trans, rot = [], []
    for k in range(len(estimate) - 1):
        e = relative(relative(reference[k], reference[k + 1]), relative(estimate[k], estimate[k + 1]))
        trans.append(np.hypot(e[0], e[1]))
        rot.append(abs(wrap_angle(e[2])))
    return np.array(trans), np.array(rot)


def rpe_summary(estimate: np.ndarray, reference: np.ndarray) -> dict:
    """RMSE, mean and 95th percentile of the consecutive-motion errors (m; degrees for display)."""
    t, r = consecutive_errors(estimate, reference)
    if not len(t):
        return {"pairs": 0}
    return {"pairs": int(len(t)), "trans_rmse_m": float(np.sqrt(np.mean(t ** 2))), "trans_mean_m": float(t.mean()),
            "trans_p95_m": float(np.percentile(t, 95)), "rot_rmse_deg": float(np.degrees(np.sqrt(np.mean(r ** 2)))),
            "rot_mean_deg": float(np.degrees(r.mean())), "rot_p95_deg": float(np.degrees(np.percentile(r, 95)))}


def end_error(estimate: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """(dx, dy, dψ) of the last estimated pose against the reference, both started at the
    reference's first pose (m, m, rad; in the reference's world frame)."""
    aligned = compose(reference[0], relative(estimate[0], estimate[-1]))
    d = aligned - reference[-1]
    return np.array([d[0], d[1], wrap_angle(d[2])])
