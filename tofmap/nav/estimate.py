"""From navdata to fused navigation states: outliers → still calibration → attitude →
velocity → position, restarted cleanly across gaps: ``prepare`` (``tofmap.nav.inputs``), then the
complementary filters (``tofmap.nav.complementary``) or the error-state Kalman filter
(``tofmap.nav.ekf``).

World frame of the estimate (docs/conventions.md): z up, origin at the body's
position at the first sample, yaw zero where the first firmware yaw is zero (without
firmware: where the first magnetometer heading is zero; without either: the first
sample's heading).
"""
from __future__ import annotations

from tofmap.errors import TofmapError
from tofmap.nav.calibration import Calibration
from tofmap.nav.complementary import complementary_estimate
from tofmap.nav.config import NavConfig
from tofmap.nav.ekf import ekf_estimate
from tofmap.nav.inputs import NavResult, prepare
from tofmap.read.navdata_text import NavData


def estimate_navigation(nav: NavData, config: NavConfig | None = None,
                        calibration: Calibration | None = None) -> NavResult:
    """Fuse a recording's navdata into attitude, velocity and position:
    complementary filters (default) or, with ``config.method = "ekf"``, the
    error-state Kalman filter. A given ``calibration`` replaces the still calibration
    and brings its fitted weights."""
    cfg = config or NavConfig()
    if calibration is not None:
        cfg = calibration.apply_to(cfg)
    inp = prepare(nav, cfg, calibration)
    if cfg.method == "complementary":
        return complementary_estimate(inp, cfg)
    if cfg.method == "ekf":
        return ekf_estimate(inp, cfg)
    raise TofmapError(f"unknown navigation method '{cfg.method}'; known: complementary, ekf")
