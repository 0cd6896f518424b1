"""Occupancy grid from scans at known poses, written the ROS map_server way.

Log-odds per cell: each beam's end cell gains ``hit_logodds``, the cells it crosses
before it lose ``miss_logodds`` (beams without a return mark nothing). Cells are
``resolution_m`` squares in the world plane. On disk (map_server convention): a PGM
(P5, 8 bit, top row = largest y) with occupied 0, free 254, unknown 205, and a YAML
with ``image``, ``resolution`` (m/pixel), ``origin`` (x, y, yaw of the lower-left
pixel, m, m, rad), ``negate`` 0, ``occupied_thresh`` and ``free_thresh`` (the
probabilities the trinary image was cut at). The PNG is the same image.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from tofmap.atomic import atomic_path, atomic_write_text
from tofmap.scan2d.scan import Scan, transform_points

OCCUPIED, FREE, UNKNOWN = 0, 254, 205


@dataclass
class OccupancyGrid:
    """Log-odds (rows = y, columns = x, row 0 at ``origin`` y), cell size (m), origin (m)."""

    logodds: np.ndarray
    resolution_m: float
    origin: tuple[float, float]

    def probability(self) -> np.ndarray:
        return 1.0 - 1.0 / (1.0 + np.exp(self.logodds))

    def trinary(self, occupied_thresh: float = 0.65, free_thresh: float = 0.196) -> np.ndarray:
        """uint8 image, top row = largest y: occupied 0, free 254, unknown 205."""
        p = self.probability()
        img = np.full(p.shape, UNKNOWN, np.uint8)
        seen = self.logodds != 0
        img[seen & (p > occupied_thresh)] = OCCUPIED
        img[seen & (p < free_thresh)] = FREE
        return img[::-1]


def build_grid(scans: list[Scan], poses: np.ndarray, resolution_m: float = 0.05, hit_logodds: float = 0.85,
               miss_logodds: float = 0.4, max_range_m: float = 30.0, margin_m: float = 1.0) -> OccupancyGrid:
    """Occupancy grid of ``scans`` placed at world ``poses`` (N, 3)."""
    ends, origins = [], []
    for scan, pose in zip(scans, poses):
        ok = scan.valid & (scan.ranges <= max_range_m)
        r, a = scan.ranges[ok], scan.angles[ok]
        ends.append(transform_points(pose, np.column_stack([r * np.cos(a), r * np.sin(a)])))
        origins.append(np.repeat(np.asarray(pose, dtype=float)[None, :2], len(r), axis=0))
    ends_all = np.concatenate(ends) if ends else np.zeros((0, 2))
    origins_all = np.concatenate(origins) if origins else np.zeros((0, 2))
    extent = np.concatenate([ends_all, np.asarray(poses, dtype=float)[:, :2]])
    lo = np.floor((extent.min(axis=0) - margin_m) / resolution_m) * resolution_m
    hi = extent.max(axis=0) + margin_m
    shape = (int(np.ceil((hi[1] - lo[1]) / resolution_m)) + 1, int(np.ceil((hi[0] - lo[0]) / resolution_m)) + 1)
    L = np.zeros(shape[0] * shape[1])

    def cells(p: np.ndarray) -> np.ndarray:
        ij = np.floor((p - lo) / resolution_m).astype(np.int64)
        return ij[:, 1] * shape[1] + ij[:, 0]

    # free space: samples every half cell along each beam, stopping one cell short of the end
    chunk = 20000
    for s in range(0, len(ends_all), chunk):
        o, e = origins_all[s:s + chunk], ends_all[s:s + chunk]
        length = np.linalg.norm(e - o, axis=1)
        n = np.maximum(((length - resolution_m) / (0.5 * resolution_m)).astype(int), 0)
        beam = np.repeat(np.arange(len(o)), n)
        k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        f = (k * 0.5 * resolution_m / np.maximum(length[beam], 1e-9))[:, None]
        samples = o[beam] + f * (e[beam] - o[beam])
        # one miss per cell and beam, however many samples fall in it
        free = np.unique(cells(samples) + beam.astype(np.int64) * L.size) % L.size
        np.subtract.at(L, free, miss_logodds)
    np.add.at(L, cells(ends_all), hit_logodds)
    return OccupancyGrid(np.clip(L, -20, 20).reshape(shape), resolution_m, (float(lo[0]), float(lo[1])))


def write_grid(folder: Path, grid: OccupancyGrid, name: str = "map", occupied_thresh: float = 0.65,
               free_thresh: float = 0.196) -> list[str]:
    """``name``.pgm, ``name``.yaml and ``name``.png in ``folder``; returns the file names."""
    import matplotlib.pyplot as plt

    img = grid.trinary(occupied_thresh, free_thresh)
    with atomic_path(folder / f"{name}.pgm") as tmp:
        tmp.write_bytes(f"P5\n# tofmap scan2d occupancy grid\n{img.shape[1]} {img.shape[0]}\n255\n".encode()
                        + img.tobytes())
    atomic_write_text(folder / f"{name}.yaml", (
        f"image: {name}.pgm\nresolution: {grid.resolution_m:.6f}\n"
        f"origin: [{grid.origin[0]:.6f}, {grid.origin[1]:.6f}, 0.0]\nnegate: 0\n"
        f"occupied_thresh: {occupied_thresh}\nfree_thresh: {free_thresh}\n"))
    with atomic_path(folder / f"{name}.png") as tmp:
        plt.imsave(tmp, img, cmap="gray", vmin=0, vmax=255)
    return [f"{name}.pgm", f"{name}.yaml", f"{name}.png"]
