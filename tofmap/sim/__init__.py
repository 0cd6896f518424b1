"""Synthetic recordings with exact ground truth: ``simulate(scenario, out)`` writes a
recording folder (docs/recording.md) for one of ``SCENARIOS``; see docs/simulation.md."""
from tofmap.sim.config import SimConfig
from tofmap.sim.record import SCENARIOS, simulate

__all__ = ["SCENARIOS", "SimConfig", "simulate"]
