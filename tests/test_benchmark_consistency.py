"""benchmarks/tum_consistency.py's measures, on a made-up room seen from known poses:
depth points agree best at the poses they were seen from, and a depth scale error is
found as the multiplier that undoes it."""
from __future__ import annotations

import numpy as np
import pytest

from benchmark_scripts import load_benchmark
from poses import pose


@pytest.fixture(scope="module")
def bench():
    return load_benchmark("tum_consistency")


def room(rng: np.random.Generator) -> np.ndarray:
    """World points on the planes x = 2, y = ±1.5, z = −1 and a box face x = 1.2, 1 mm noise
    (new samples on every call)."""
    n = 6000
    a, b = rng.uniform(-1.5, 1.5, n), rng.uniform(-1.0, 1.0, n)
    parts = [np.column_stack([np.full(n, 2.0), a, b]),
             np.column_stack([rng.uniform(0, 2, n), np.full(n, 1.5), b]),
             np.column_stack([rng.uniform(0, 2, n), np.full(n, -1.5), b]),
             np.column_stack([rng.uniform(0, 2, n), a, np.full(n, -1.0)]),
             np.column_stack([np.full(n // 4, 1.2), rng.uniform(-0.3, 0.3, n // 4), rng.uniform(-0.9, -0.3, n // 4)])]
    pts = np.concatenate(parts)
    return pts + rng.normal(0, 0.001, pts.shape)


def seen_room(seed: int) -> tuple[np.ndarray, np.ndarray, list[np.ndarray]]:
    """30 frames at 10 Hz turning 2° and moving 3 cm a frame: times (s), true poses
    (world ← camera) and each frame's own samples of the room in camera axes."""
    rng = np.random.default_rng(seed)
    t = np.arange(30) * 0.1
    true = np.stack([pose((0, 0, np.radians(2.0 * k)), (0.03 * k, 0.01 * k, 0)) for k in range(len(t))])
    return t, true, [(room(rng) - T[:3, 3]) @ T[:3, :3] for T in true]


def test_points_agree_best_at_the_poses_they_were_seen_from(bench):
    t, true, points = seen_room(3)
    drifted = np.stack([pose((0, 0, np.radians(0.05 * k))) @ T for k, T in enumerate(true)])
    at_truth = bench.leave_out_residuals(points, t, true, every=5, gap_s=1.0)
    at_drift = bench.leave_out_residuals(points, t, drifted, every=5, gap_s=1.0)
    rms = lambda r: float(np.sqrt(np.mean(r ** 2)))  # noqa: E731
    assert len(at_truth) > 1000 and rms(at_truth) < 0.002
    assert rms(at_drift) > 3 * rms(at_truth)   # 0.05° a frame: ~1.5° at the end


def test_depth_multiplier_finds_a_depth_scale_error(bench):
    t, true, points = seen_room(4)
    judged = set(range(1, len(t), 2))   # every=2 judges the odd frames; the maps hold the even ones
    points = [p * 1.01 if i in judged else p for i, p in enumerate(points)]   # those frames read 1 % long
    pixels = [np.zeros((len(p), 2), int) for p in points]                      # one block
    m = bench.depth_multipliers(points, pixels, t, true, every=2, gap_s=1.0, block=1)
    assert m.shape == (1, 1) and m[0, 0] == pytest.approx(1 / 1.01, abs=0.001)
