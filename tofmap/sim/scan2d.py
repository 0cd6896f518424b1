"""A planar laser scanner in a furnished 2D lab room, with exact ground truth.

The room is a set of line segments in the world plane (metres, z up, yaw
counter-clockwise from +x): an 8 × 6 m room, x ∈ [−4, 4], y ∈ [−3, 3], with a
door recess, a pillar, cabinets, boxes and the legs of a table and chairs. The
scanner is Hokuyo UTM-30LX-like (its data sheet): 270° field of view in 0.25°
steps (1081 beams), 40 Hz, 0.1–30 m, Gaussian range noise of a stated σ
(data sheet: ±30 mm accuracy, < 10 mm repeatability; default σ = 10 mm). A beam
that hits nothing within range returns NaN.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tofmap.scan2d.scan import Scan, compose
from tofmap.units import wrap_angle


@dataclass(frozen=True)
class LaserConfig:
    """Scanner model: field of view and step (rad), range limits (m), rate (Hz), noise σ (m)."""

    fov_rad: float = np.radians(270.0)
    step_rad: float = np.radians(0.25)
    min_range_m: float = 0.1
    max_range_m: float = 30.0
    rate_hz: float = 40.0
    noise_m: float = 0.01

    @property
    def angles(self) -> np.ndarray:
        n = int(round(self.fov_rad / self.step_rad)) + 1
        return -self.fov_rad / 2 + self.step_rad * np.arange(n)


def _polygon(*corners) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    pts = list(corners)
    return [(pts[k], pts[(k + 1) % len(pts)]) for k in range(len(pts))]


def _box(x0: float, y0: float, x1: float, y1: float):
    return _polygon((x0, y0), (x1, y0), (x1, y1), (x0, y1))


def lab_room() -> np.ndarray:
    """The furnished lab room as segments (M, 2, 2): [[x0, y0], [x1, y1]] in metres."""
    segs = []
    # outer walls with a 1 m door recess (0.4 m deep) in the north wall and a window bay east
    segs += [((-4, -3), (4, -3)), ((4, -3), (4, -0.8)), ((4, -0.8), (4.3, -0.8)), ((4.3, -0.8), (4.3, 0.8)),
             ((4.3, 0.8), (4, 0.8)), ((4, 0.8), (4, 3)), ((4, 3), (1.5, 3)), ((1.5, 3), (1.5, 3.4)),
             ((1.5, 3.4), (0.5, 3.4)), ((0.5, 3.4), (0.5, 3)), ((0.5, 3), (-4, 3)), ((-4, 3), (-4, -3))]
    segs += _box(2.4, -0.6, 2.8, -0.2)          # pillar
    segs += _box(-3.9, 1.6, -3.3, 2.9)          # cabinet, north-west corner
    segs += _box(2.8, 2.4, 3.9, 2.9)            # shelf along the north wall
    segs += _box(-2.6, -2.9, -1.4, -2.3)        # boxes along the south wall
    segs += _box(-1.2, -2.9, -0.8, -2.5)
    segs += _polygon((2.6, -2.2), (3.3, -2.6), (3.6, -2.1), (2.9, -1.7))   # a crate standing askew
    for x, y in [(-2.6, 0.4), (-1.4, 0.4), (-2.6, 1.2), (-1.4, 1.2)]:      # table legs (5 cm square)
        segs += _box(x, y, x + 0.05, y + 0.05)
    for x, y in [(2.2, 1.1), (2.6, 1.1), (2.2, 1.5), (2.6, 1.5)]:          # chair legs (3 cm square)
        segs += _box(x, y, x + 0.03, y + 0.03)
    return np.array(segs, dtype=float)


def ray_cast(segments: np.ndarray, pose, angles: np.ndarray, max_range_m: float) -> np.ndarray:
    """Exact ranges (m) of rays from ``pose`` (x, y, ψ) at scanner ``angles`` to the nearest
    segment; NaN where no segment lies within ``max_range_m``."""
    x, y, psi = pose
    d = np.column_stack([np.cos(angles + psi), np.sin(angles + psi)])      # (N, 2) ray directions
    a, b = segments[:, 0], segments[:, 1]                                  # (M, 2)
    e = b - a
    w = a - np.array([x, y])
    # ray o + t·d meets a + u·e:  t·d − u·e = w  (Cramer's rule for every ray × segment)
    den = d[:, None, 0] * -e[None, :, 1] - d[:, None, 1] * -e[None, :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[None, :, 0] * -e[None, :, 1] - w[None, :, 1] * -e[None, :, 0]) / den
        u = (d[:, None, 0] * w[None, :, 1] - d[:, None, 1] * w[None, :, 0]) / den
    hit = (np.abs(den) > 1e-12) & (t > 1e-9) & (u >= 0) & (u <= 1)
    t = np.where(hit, t, np.inf).min(axis=1)
    return np.where(t <= max_range_m, t, np.nan)


def simulate_scan(pose, segments: np.ndarray | None = None, config: LaserConfig | None = None,
                  rng: np.random.Generator | None = None, timestamp: float = 0.0) -> Scan:
    """One scan taken at world pose (x, y, ψ); noise-free when ``rng`` is None.
    The scan's ``pose`` is the exact one."""
    cfg = config or LaserConfig()
    segs = lab_room() if segments is None else segments
    angles = cfg.angles
    r = ray_cast(segs, pose, angles, cfg.max_range_m)
    if rng is not None and cfg.noise_m > 0:
        r = r + rng.normal(0.0, cfg.noise_m, r.shape)
    r = np.where(r >= cfg.min_range_m, r, np.nan)
    return Scan(float(timestamp), angles, r, pose=np.asarray(pose, dtype=float))


def triangle_path(start=(-1.5, -1.0, 0.0), side_m: float = 3.0, speed_m_s: float = 0.5,
                  turn_rate_rad_s: float = np.radians(60.0), rate_hz: float = 40.0) -> tuple[np.ndarray, np.ndarray]:
    """A closed equilateral triangle flown counter-clockwise: straight legs along the
    heading at ``speed_m_s``, turns of 120° on the spot at the corners; back to the
    start pose. Returns times (N,) s and world poses (N, 3) (x, y, ψ) at ``rate_hz``."""
    def leg(duration):
        return np.linspace(0.0, 1.0, max(2, int(round(duration * rate_hz)) + 1))[1:]

    poses = [np.asarray(start, dtype=float)]
    for _ in range(3):
        p0 = poses[-1]
        for s in leg(side_m / speed_m_s):
            poses.append(compose(p0, (s * side_m, 0.0, 0.0)))
        p1 = poses[-1]
        for s in leg(np.radians(120.0) / turn_rate_rad_s):
            poses.append(np.array([p1[0], p1[1], wrap_angle(p1[2] + s * np.radians(120.0))]))
    poses = np.array(poses)
    poses[-1] = np.asarray(start, dtype=float)   # exactly closed
    return np.arange(len(poses)) / rate_hz, poses


def simulate_sequence(times: np.ndarray, poses: np.ndarray, config: LaserConfig | None = None, seed: int = 0,
                      segments: np.ndarray | None = None) -> list[Scan]:
    """Scans along a path (times in s, poses (N, 3) world), noise from ``seed``."""
    rng = np.random.default_rng(seed)
    segs = lab_room() if segments is None else segments
    return [simulate_scan(p, segs, config, rng, t) for t, p in zip(times, poses)]
