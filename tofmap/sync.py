"""Navigation states at the ToF frames' timestamps.

Frame timestamps are on the camera clock; navigation on the navdata clock:
t_nav = t_camera − time_offset (camera − navdata, s). Positions are interpolated
linearly and rotations by slerp. A frame whose neighbouring navigation samples are
more than ``max_gap_s`` apart, or that lies outside the navigation's span, is
uncovered.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from tofmap.trajectory import Trajectory

#: navigation samples further apart than this (s) leave the frames between them uncovered
MAX_SYNC_GAP_S = 0.05


def increasing_stamps(t: np.ndarray) -> np.ndarray:
    """Mask of the samples later than every earlier one: a repeated or backward stamp is not used."""
    t = np.asarray(t, dtype=float)
    return t > np.maximum.accumulate(np.r_[-np.inf, t[:-1]])


def covered_frames(nav_t: np.ndarray, frame_t: np.ndarray, time_offset_s: float = 0.0,
                   max_gap_s: float = MAX_SYNC_GAP_S) -> np.ndarray:
    """Mask (N,) of the frames (camera clock, s) that navigation samples at ``nav_t``
    (navdata clock, s; repeated or backward stamps are not used) cover: inside their span
    and between two samples at most ``max_gap_s`` apart."""
    t = np.asarray(nav_t, dtype=float)
    t = t[increasing_stamps(t)]
    tn = np.asarray(frame_t, dtype=float) - time_offset_s
    idx = np.clip(np.searchsorted(t, tn, side="right"), 0, len(t))
    idx[tn == t[-1]] = len(t) - 1  # a frame exactly at the last sample is covered, like one at the first
    inside = (idx > 0) & (idx < len(t))
    covered = inside.copy()
    covered[inside] = (t[idx[inside]] - t[idx[inside] - 1]) <= max_gap_s
    return covered


def nav_poses_at(states: pd.DataFrame, frame_t: np.ndarray, time_offset_s: float = 0.0,
                 max_gap_s: float = MAX_SYNC_GAP_S) -> tuple[np.ndarray, np.ndarray]:
    """Body poses T_WB (N, 4, 4) at the frame times and the covered mask (N,;
    ``covered_frames``). Uncovered frames get the identity pose (never used as a pose:
    check the mask)."""
    states = states[increasing_stamps(states["t"].to_numpy())]
    t = states["t"].to_numpy()
    tn = np.asarray(frame_t, dtype=float) - time_offset_s
    covered = covered_frames(t, frame_t, time_offset_s, max_gap_s)
    poses = np.tile(np.eye(4), (len(tn), 1, 1))
    if covered.any():
        traj = Trajectory(t, states[["x", "y", "z"]].to_numpy(),
                          Rotation.from_quat(states[["qx", "qy", "qz", "qw"]].to_numpy()))
        poses[covered] = traj.interpolate(tn[covered]).matrices()
    return poses, covered


@dataclass(frozen=True)
class Coverage:
    """Which frames a navigation covers (``covered_frames``) and where the others lie:
    before its first sample, after its last, or in a gap between samples. Times are on
    the camera clock (s); the navigation's span is moved onto it by ``time_offset_s``."""

    covered: np.ndarray          # (N,) bool
    frame_t: np.ndarray          # (N,) s, camera clock
    nav_span: tuple[float, float]  # first and last navigation sample, camera clock (s)
    time_offset_s: float

    @classmethod
    def of(cls, nav_t: np.ndarray, frame_t: np.ndarray, time_offset_s: float = 0.0,
           max_gap_s: float = MAX_SYNC_GAP_S) -> "Coverage":
        t = np.asarray(nav_t, dtype=float)
        frame_t = np.asarray(frame_t, dtype=float)
        return cls(covered_frames(t, frame_t, time_offset_s, max_gap_s), frame_t,
                   (float(t.min()) + time_offset_s, float(t.max()) + time_offset_s), time_offset_s)

    @property
    def complete(self) -> bool:
        return bool(self.covered.all())

    def parts(self) -> dict[str, np.ndarray]:
        """Indices of the uncovered frames, by where they lie: "before", "after", "gaps"."""
        out = ~self.covered
        before = out & (self.frame_t < self.nav_span[0])
        after = out & (self.frame_t > self.nav_span[1])
        return {"before": np.flatnonzero(before), "after": np.flatnonzero(after),
                "gaps": np.flatnonzero(out & ~before & ~after)}

    def to_dict(self) -> dict:
        """Counts, the navigation's span and each uncovered part's frames ([first, last] runs) and
        times (s, camera clock); ``describe_coverage`` words it."""
        parts = {}
        for name, idx in self.parts().items():
            if len(idx):
                parts[name] = {"frames": int(len(idx)), "frame_runs": index_runs(idx),
                               "start_s": float(self.frame_t[idx[0]]), "end_s": float(self.frame_t[idx[-1]])}
        return {"frames": int(len(self.covered)), "covered": int(self.covered.sum()),
                "first_frame_s": float(self.frame_t[0]), "navigation_start_s": self.nav_span[0],
                "navigation_end_s": self.nav_span[1], "time_offset_s": self.time_offset_s, "uncovered": parts}

    def describe(self) -> str:
        return describe_coverage(self.to_dict())


def describe_coverage(d: dict) -> str:
    """``Coverage.to_dict`` in one line: how many frames are covered, and which lie
    outside (frame indices, seconds after the first frame)."""
    t0 = d["first_frame_s"]
    where = {"before": "before its start", "after": "after its end", "gaps": "in gaps between its samples"}
    parts = [f"{p['frames']} {where[name]} ({format_runs(p['frame_runs'])}, "
             f"{p['start_s'] - t0:.2f}–{p['end_s'] - t0:.2f} s)" for name, p in d["uncovered"].items()]
    return (f"the navigation covers {d['covered']} of {d['frames']} frames (it spans "
            f"{d['navigation_start_s'] - t0:.2f}–{d['navigation_end_s'] - t0:.2f} s after the first frame, "
            f"camera clock at time offset {d['time_offset_s']:+.3f} s)"
            + (": outside it " + ", ".join(parts) if parts else ""))


def index_runs(idx: np.ndarray) -> list[list[int]]:
    """Sorted indices as runs of consecutive ones, [first, last] each: [[0, 59], [61, 61]]."""
    idx = np.asarray(idx, dtype=int)
    if not len(idx):
        return []
    breaks = np.flatnonzero(np.diff(idx) != 1)
    return [[int(a), int(b)] for a, b in zip(idx[np.r_[0, breaks + 1]], idx[np.r_[breaks, len(idx) - 1]])]


def format_runs(runs: list[list[int]], most: int = 4) -> str:
    """"frame 7" or "frames 0–59, 61, …": the first ``most`` runs and a count of the rest."""
    words = [f"{a}" if a == b else f"{a}–{b}" for a, b in runs]
    single = len(runs) == 1 and runs[0][0] == runs[0][1]
    return (("frame " if single else "frames ") + ", ".join(words[:most])
            + (f", … {len(words) - most} more" if len(words) > most else ""))
