"""Accuracy against ground truth: attitude, trajectories and maps (against the true scene)."""
