"""Navigation plots: each writes a PNG of the documented pixel size from small synthetic data."""
from __future__ import annotations

import struct

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from tofmap.nav import plots
from tofmap.nav.filters import iir_lowpass, moving_average

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG_SIGNATURE
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def expected(figsize) -> tuple[int, int]:
    return round(figsize[0] * plots.DPI), round(figsize[1] * plots.DPI)


@pytest.fixture
def t():
    return 1.7e9 + np.arange(400) / 200.0


def test_filter_before_after(tmp_path, t):
    rng = np.random.default_rng(0)
    raw = np.radians(5.0 * np.sin(2 * np.pi * 0.5 * (t - t[0])) + rng.normal(0, 0.5, len(t)))
    out = plots.plot_filter_before_after(t, raw, {"moving average, 20": moving_average(raw, 20),
                                                  "IIR 2 Hz": iir_lowpass(raw, 2.0, 200.0)},
                                         "roll", tmp_path / "sub" / "filter.png")
    assert out == tmp_path / "sub" / "filter.png"
    assert out.stat().st_size > 1000
    assert png_size(out) == expected(plots.FIGSIZE_FILTER)
    # a single filtered array works too, and no temporary file is left behind
    out2 = plots.plot_filter_before_after(t, raw, moving_average(raw, 5), "roll", tmp_path / "f2.png")
    assert png_size(out2) == expected(plots.FIGSIZE_FILTER)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f2.png", "sub"]


def test_attitude_vs_truth(tmp_path, t):
    tau = t - t[0]
    # yaw crossing ±180° exercises the unwrapping
    truth = Rotation.from_euler("ZYX", np.column_stack([np.radians(170 + 20 * tau), 0.02 * np.sin(tau),
                                                        0.01 * np.cos(tau)]))
    a = Rotation.from_euler("z", 30, degrees=True)
    b = Rotation.from_euler("z", -90, degrees=True)
    est = a.inv() * truth * b.inv()
    noisy = Rotation.from_rotvec(np.radians(0.5) * np.random.default_rng(1).normal(size=(len(t), 3))) * est
    out = plots.plot_attitude_vs_truth(t, {"fused": est, "gyro": noisy, "other": noisy}, truth,
                                       tmp_path / "att.png", align=(a, b))
    assert out.stat().st_size > 1000
    assert png_size(out) == expected(plots.FIGSIZE_ATTITUDE)
    # without an alignment (identity)
    out = plots.plot_attitude_vs_truth(t, {"fused": truth}, truth, tmp_path / "att2.png")
    assert png_size(out) == expected(plots.FIGSIZE_ATTITUDE)


def test_position_vs_truth(tmp_path, t):
    tau = t - t[0]
    truth = np.column_stack([np.sin(tau), np.cos(tau) - 1, 1 + 0.1 * tau])
    est = truth + 0.05 * tau[:, None]
    out = plots.plot_position_vs_truth(t, est, truth, tmp_path / "pos.png", title="synthetic",
                                       estimates={"EKF": truth * 1.02})
    assert out.stat().st_size > 1000
    assert png_size(out) == expected(plots.FIGSIZE_POSITION)
