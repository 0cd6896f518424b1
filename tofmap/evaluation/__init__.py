"""Accuracy against ground truth: attitude, trajectories (and later maps)."""
