"""Memory-mapped frame stacks: ``frames.npy`` (N, H, W, 3) float32, metres, camera
frame C, with optional ``confidence.npy`` and ``amplitude.npy`` (N, H, W), and
``frames.txt`` holding one timestamp ``t`` (s, camera clock) a line, or ``t index``
with index 0, 1, 2, … ('#' comments). Z = 0 or NaN marks an invalid pixel.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tofmap.atomic import atomic_path, atomic_write_text
from tofmap.errors import TofmapError
from tofmap.read.frames import Frame, FrameSource, clean_xyz, normalise_confidence
from tofmap.read.frames_npz import parse_timestamp
from tofmap.text import check_regular_file, read_text

INDEX_NAME = "frames.txt"
XYZ_NAME = "frames.npy"
CONFIDENCE_NAME = "confidence.npy"
AMPLITUDE_NAME = "amplitude.npy"


def read_stack_index(index: Path) -> np.ndarray:
    """Timestamps (s) from a ``t`` or ``t index`` list; the index must count 0, 1, 2, …"""
    text = read_text(index)
    times: list[float] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts or parts[0].startswith("#"):
            continue
        if len(parts) > 2:
            raise TofmapError(f"expected 't' or 't index', found {len(parts)} fields", path=index, line=lineno)
        t = parse_timestamp(parts[0], index, lineno)
        if len(parts) == 2 and parts[1] != str(len(times)):
            raise TofmapError(f"frame index '{parts[1]}' should be {len(times)} (one line a stack row, in order)",
                              path=index, line=lineno)
        times.append(t)
    t = np.asarray(times, dtype=np.float64)
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        k = int(np.argmax(np.diff(t) <= 0)) + 1
        raise TofmapError(f"frame timestamps are not increasing at frame {k}", path=index, frame=k)
    return t


def _open_npy(path: Path) -> np.ndarray:
    check_regular_file(path)
    try:
        return np.load(path, mmap_mode="r", allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise TofmapError(f"cannot open as a .npy array: {exc}", path=path) from exc


class NpyStackFrames(FrameSource):
    """Frames from memory-mapped ``.npy`` stacks: only the timestamps are in memory,
    a frame's pixels are read from disk when the frame is asked for."""

    format_name = "npy-stack"

    def __init__(self, folder: str | Path):
        self.path = Path(folder)
        self.timestamps = read_stack_index(self.path / INDEX_NAME)
        xyz_path = self.path / XYZ_NAME
        self.xyz = _open_npy(xyz_path)
        if self.xyz.ndim != 4 or self.xyz.shape[3] != 3 or not np.issubdtype(self.xyz.dtype, np.floating):
            raise TofmapError(f"expected a float (N, H, W, 3) array, found {self.xyz.dtype} {self.xyz.shape}",
                              path=xyz_path)
        n, h, w, _ = self.xyz.shape
        if n != len(self.timestamps):
            raise TofmapError(f"holds {n} frames but {INDEX_NAME} lists {len(self.timestamps)} timestamps",
                              path=xyz_path)
        self.confidence = self._optional(CONFIDENCE_NAME)
        self.amplitude = self._optional(AMPLITUDE_NAME)
        self.expected_shape = (h, w)

    def _optional(self, name: str) -> np.ndarray | None:
        path = self.path / name
        if not path.exists():
            return None
        arr = _open_npy(path)
        if arr.shape != self.xyz.shape[:3]:
            raise TofmapError(f"has shape {arr.shape}, expected {self.xyz.shape[:3]} like {XYZ_NAME}", path=path)
        return arr

    def _read(self, i: int) -> Frame:
        conf = None if self.confidence is None else normalise_confidence(np.array(self.confidence[i]))
        amp = None if self.amplitude is None else np.array(self.amplitude[i], dtype=np.float32)
        return Frame(i, float(self.timestamps[i]), clean_xyz(self.xyz[i]), conf, amp)


def write_npy_stack(folder: str | Path, times, xyz_stack: np.ndarray, confidence: np.ndarray | None = None,
                    amplitude: np.ndarray | None = None) -> None:
    """Write a stack: ``xyz_stack`` (N, H, W, 3) metres (NaN where invalid) as float32,
    ``confidence`` (N, H, W) in [0, 1] as float32, ``amplitude`` (N, H, W) as float32,
    and ``frames.txt`` with ``t index`` lines. Each file is written atomically."""
    folder = Path(folder)
    xyz_stack = np.asarray(xyz_stack, dtype=np.float32)
    times = np.asarray(times, dtype=np.float64)
    if xyz_stack.ndim != 4 or xyz_stack.shape[3] != 3 or len(times) != len(xyz_stack):
        raise ValueError(f"need (N, H, W, 3) xyz and N times, got {xyz_stack.shape} and {len(times)}")
    arrays = {XYZ_NAME: xyz_stack}
    for name, arr in ((CONFIDENCE_NAME, confidence), (AMPLITUDE_NAME, amplitude)):
        if arr is not None:
            arr = np.asarray(arr, dtype=np.float32)
            if arr.shape != xyz_stack.shape[:3]:
                raise ValueError(f"{name} has shape {arr.shape}, expected {xyz_stack.shape[:3]}")
            arrays[name] = arr
    for name, arr in arrays.items():
        with atomic_path(folder / name) as tmp:
            with open(tmp, "wb") as fh:
                np.save(fh, arr)
    lines = ["# t[s] index  (camera clock)"] + [f"{t:.6f} {k}" for k, t in enumerate(times)]
    atomic_write_text(folder / INDEX_NAME, "\n".join(lines) + "\n")
