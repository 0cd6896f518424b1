"""A timed sequence of poses T_WX (X → world) and its file forms: TUM (with times) and
KITTI odometry poses (without)."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from tofmap.atomic import atomic_write_text
from tofmap.errors import TofmapError


@dataclass
class Trajectory:
    """Poses at times ``t`` (s): positions (N, 3) in metres and orientations as a scipy
    Rotation of length N (X → world)."""

    t: np.ndarray
    positions: np.ndarray
    rotations: Rotation

    def __len__(self) -> int:
        return len(self.t)

    @classmethod
    def from_matrices(cls, t, matrices: np.ndarray) -> "Trajectory":
        m = np.asarray(matrices, dtype=float)
        return cls(np.asarray(t, float), m[:, :3, 3].copy(), Rotation.from_matrix(m[:, :3, :3]))

    def matrices(self) -> np.ndarray:
        """(N, 4, 4) homogeneous poses."""
        out = np.tile(np.eye(4), (len(self), 1, 1))
        out[:, :3, :3] = self.rotations.as_matrix()
        out[:, :3, 3] = self.positions
        return out

    def interpolate(self, t: np.ndarray) -> "Trajectory":
        """Poses at times ``t`` (inside the trajectory's span): positions linearly,
        rotations by slerp."""
        t = np.asarray(t, float)
        if len(self) < 2 or t.min() < self.t[0] or t.max() > self.t[-1]:
            raise ValueError("interpolation times outside the trajectory")
        pos = np.column_stack([np.interp(t, self.t, self.positions[:, k]) for k in range(3)])
        return Trajectory(t, pos, Slerp(self.t, self.rotations)(t))

    def path_length(self) -> float:
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory (``t tx ty tz qx qy qz qw``, '#' comments; UTF-8 text)."""
    from tofmap.text import read_text

    path = Path(path)
    rows = []
    text = read_text(path)
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise TofmapError(f"expected 8 values 't tx ty tz qx qy qz qw', found {len(parts)}",
                              path=path, line=lineno)
        try:
            vals = [float(p) for p in parts]
        except ValueError as exc:
            raise TofmapError(f"not a number: {exc}", path=path, line=lineno) from exc
        if not np.all(np.isfinite(vals)):
            raise TofmapError("non-finite value", path=path, line=lineno)
        q = np.array(vals[4:])
        if not 0.9 < np.linalg.norm(q) < 1.1:
            raise TofmapError(f"quaternion norm {np.linalg.norm(q):.3f} is not 1", path=path, line=lineno)
        rows.append(vals)
    if not rows:
        raise TofmapError("no poses in trajectory file", path=path)
    a = np.array(rows)
    if np.any(np.diff(a[:, 0]) <= 0):
        bad = int(np.argmax(np.diff(a[:, 0]) <= 0)) + 1
        raise TofmapError(f"timestamps are not increasing (pose {bad + 1})", path=path)
    return Trajectory(a[:, 0], a[:, 1:4], Rotation.from_quat(a[:, 4:8]))


def write_tum(path: str | Path, traj: Trajectory, comment: str = "") -> None:
    """Write a TUM trajectory atomically; ``comment`` becomes '#' header lines."""
    q = traj.rotations.as_quat()  # x, y, z, w
    lines = [f"# {c}" for c in comment.splitlines() if c] + ["# timestamp tx ty tz qx qy qz qw"]
    for t, p, qq in zip(traj.t, traj.positions, q):
        lines.append(" ".join([f"{t:.6f}"] + [_fixed(v, 6) for v in p] + [_fixed(v, 8) for v in qq]))
    atomic_write_text(path, "\n".join(lines) + "\n")


def _fixed(value: float, digits: int) -> str:
    """``value`` with ``digits`` decimals; one that rounds to zero is "0.000…", never
    "-0.000…" (the sign of a 1e-19 residue is noise)."""
    text = f"{value:.{digits}f}"
    return text[1:] if text[0] == "-" and not text.strip("-0.") else text


def write_kitti(path: str | Path, traj: Trajectory) -> None:
    """Write the poses as a KITTI odometry pose file, atomically: one pose a line, the 12
    numbers of the row-major 3 × 4 [R | t] of T_WX, as they are (in the world frame W,
    not re-expressed relative to the first pose); no times — line k is pose k of the
    trajectory (the TUM file written beside it has the same poses, with times)."""
    m = traj.matrices()[:, :3, :].reshape(len(traj), 12) + 0.0  # + 0.0: no "-0" in the file
    atomic_write_text(path, "".join(" ".join(f"{v:.9e}" for v in row) + "\n" for row in m))
