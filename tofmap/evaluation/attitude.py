"""Attitude error against ground truth, after aligning the two frames.

An estimate R_WB and a ground truth R_GM (motion-capture world G, marker M) differ by
two constant rotations: R_GM ≈ A · R_WB · B, with A = R_GW (world alignment) and
B = R_BM (marker on the body). B is found first from relative rotations (hand–eye:
the rotation axes of body-frame motions, Kabsch), then A as the mean of the residual.
Errors are the ZYX Euler angles of (R_GM·Bᵀ)ᵀ · A·R_WB, in degrees: in the body's axes, so
roll and pitch are the body's whichever way the marker sits on it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass
class AttitudeError:
    """Per axis (yaw, pitch, roll) in degrees."""

    mean: np.ndarray
    std: np.ndarray
    rmse: np.ndarray
    samples: int

    def as_dict(self) -> dict:
        axes = ("yaw", "pitch", "roll")
        return {f"{stat}_{ax}_deg": float(getattr(self, stat)[k]) for stat in ("mean", "std", "rmse")
                for k, ax in enumerate(axes)} | {"samples": self.samples}


def body_offset(est: Rotation, gt: Rotation, step: int = 20) -> Rotation:
    """B = R_BM from relative rotations over ``step`` samples: their rotation vectors
    satisfy v_M = Bᵀ · v_B, solved by Kabsch (scipy ``align_vectors``)."""
    rel_est = (est[:-step].inv() * est[step:]).as_rotvec()
    rel_gt = (gt[:-step].inv() * gt[step:]).as_rotvec()
    keep = np.linalg.norm(rel_est, axis=1) > np.radians(0.5)
    if keep.sum() < 3:
        return Rotation.identity()
    # align_vectors(a, b) finds R with a ≈ R·b: here v_B ≈ B · v_M
    b, _ = Rotation.align_vectors(rel_est[keep], rel_gt[keep])
    return b


def align(est: Rotation, gt: Rotation, with_body_offset: bool = True) -> tuple[Rotation, Rotation]:
    """(A, B) with gt ≈ A · est · B (B = identity unless ``with_body_offset``)."""
    b = body_offset(est, gt) if with_body_offset else Rotation.identity()
    a = (gt * b.inv() * est.inv()).mean()
    return a, b


def attitude_error(est: Rotation, gt: Rotation, a: Rotation, b: Rotation) -> AttitudeError:
    """Euler (ZYX) error of the aligned estimate, degrees, per body axis: the true body
    attitude is gt · b⁻¹ (R_GB), the estimate's a · est, and the error (R_GB)ᵀ · a · est."""
    e = ((gt * b.inv()).inv() * (a * est)).as_euler("ZYX", degrees=True)
    return AttitudeError(mean=e.mean(axis=0), std=e.std(axis=0), rmse=np.sqrt((e ** 2).mean(axis=0)), samples=len(e))
