"""Pinhole back-projection: per-pixel ray directions in the camera frame C (x right,
y down, z forward), with optional Brown–Conrady distortion [k1, k2, p1, p2, k3]."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tofmap.errors import TofmapError

UNDISTORT_ITERATIONS = 50
UNDISTORT_TOLERANCE = 1e-7  # normalised image coordinates


def _distort(x: np.ndarray, y: np.ndarray, d) -> tuple[np.ndarray, np.ndarray]:
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)


def pixel_rays(shape: tuple[int, int], intr: dict, where: str | Path = "") -> np.ndarray:
    """(H, W, 3) float32 ray directions (x, y, 1) of the pixel centres in the camera
    frame C; with ``distortion`` the distorted pixel grid is undistorted iteratively."""
    h, w = shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    xd, yd = (u - intr["cx"]) / intr["fx"], (v - intr["cy"]) / intr["fy"]
    x, y = xd.copy(), yd.copy()
    d = intr.get("distortion")
    if d is not None:
        k1, k2, p1, p2, k3 = d
        for _ in range(UNDISTORT_ITERATIONS):  # fixed point x = (xd - tangential) / radial
            r2 = x * x + y * y
            radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
            dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
            x, y = (xd - dx) / radial, (yd - dy) / radial
        ex, ey = _distort(x, y, d)
        err = np.hypot(ex - xd, ey - yd)
        if not np.all(err < UNDISTORT_TOLERANCE):
            raise TofmapError(f"the distortion model {list(d)} cannot be inverted over the {w}×{h} image "
                              f"(residual {np.nanmax(err):.2g})", path=where, field="distortion")
    return np.stack([x, y, np.ones_like(x)], axis=-1).astype(np.float32)


