"""Rigid-body algebra shared by the stages (the rotations themselves are scipy's)."""
from __future__ import annotations

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """[v]× (3 × 3): the matrix with [v]× · x = v × x."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
