"""The ToF frame type and the lazy frame source every frame reader implements."""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Iterator

import numpy as np

from tofmap.errors import TofmapError
from tofmap.read.report import ReadReport


@dataclass
class Frame:
    """One ToF frame in the camera frame C (x right, y down, z forward), metres.

    ``xyz`` is (H, W, 3) float32 for organised frames (NaN where invalid) or (N, 1, 3)
    for unorganised clouds (PLY/PCD). ``confidence`` is in [0, 1] and ``amplitude`` is
    the gray value in sensor units; both (H, W) or None.
    """

    index: int
    t: float
    xyz: np.ndarray
    confidence: np.ndarray | None = None
    amplitude: np.ndarray | None = None
    organised: bool = True

    @property
    def shape(self) -> tuple[int, int]:
        return self.xyz.shape[0], self.xyz.shape[1]

    @property
    def valid(self) -> np.ndarray:
        """(H, W) bool: a finite point with positive depth."""
        z = self.xyz[..., 2]
        return np.isfinite(z) & (z > 0)

    def points(self) -> np.ndarray:
        """The valid points as (M, 3) float64, camera frame, metres."""
        return self.xyz[self.valid].astype(np.float64)


def clean_xyz(xyz: np.ndarray) -> np.ndarray:
    """float32 copy with invalid points (Z <= 0 or non-finite anywhere) set to NaN."""
    out = np.array(xyz, dtype=np.float32, copy=True)
    bad = ~np.isfinite(out).all(axis=-1) | ~(out[..., 2] > 0)
    out[bad] = np.nan
    return out


def normalise_confidence(conf: np.ndarray | None) -> np.ndarray | None:
    """Confidence as float32 in [0, 1]: integer input is divided by its type's maximum
    (Royale writes 0-255 in uint8 or uint16)."""
    if conf is None:
        return None
    conf = np.asarray(conf)
    if np.issubdtype(conf.dtype, np.integer):
        top = 255.0 if conf.max(initial=0) <= 255 else float(np.iinfo(conf.dtype).max)
        return (conf.astype(np.float32) / top).clip(0, 1)
    return conf.astype(np.float32).clip(0, 1)


def frame_index(i: int, n: int) -> int:
    """Frame ``i`` of ``n`` (negative from the end); IndexError outside 0..n-1."""
    j = i + n if i < 0 else i
    if not 0 <= j < n:
        raise IndexError(f"frame {i} out of range 0..{n - 1}")
    return j


class FrameSource:
    """A lazy, indexable sequence of frames: only timestamps are held, a frame is read
    when asked for. Subclasses set ``path``, ``timestamps`` and implement ``_read``."""

    format_name = "frames"
    path: Path
    timestamps: np.ndarray  # (N,) float64 seconds, camera clock
    expected_shape: tuple[int, int] | None = None
    #: (height, width) in pixels stated by recording.toml [camera] (None where not stated)
    declared_shape: tuple[int | None, int | None] = (None, None)
    #: what the reader found on opening (merged into the recording's report), or None
    report: ReadReport | None = None
    #: where the frames' times come from, where the layout has a choice (None: its index file)
    times_from: str | None = None

    def __len__(self) -> int:
        return len(self.timestamps)

    def __getitem__(self, i: int) -> Frame:
        i = frame_index(i, len(self))
        try:
            frame = self._read(i)
        except TofmapError:
            raise
        except Exception as exc:  # an unreadable file is the user's data, not our bug
            raise TofmapError(f"cannot read frame: {exc}", path=self.describe(i), frame=i) from exc
        if frame.organised:
            self._check_declared(frame, i)
            if i == 0 and self.expected_shape is None:
                self.expected_shape = frame.shape
            expected = self.first_shape()
            if frame.shape != expected:
                raise TofmapError(
                    f"frame has shape {frame.shape[0]}×{frame.shape[1]}, expected "
                    f"{expected[0]}×{expected[1]} like the first frame", path=self.describe(i), frame=i)
        return frame

    def __iter__(self) -> Iterator[Frame]:
        for i in range(len(self)):
            yield self[i]

    def _check_declared(self, frame: Frame, i: int) -> None:
        h, w = frame.shape
        dh, dw = self.declared_shape
        if (dh is not None and dh != h) or (dw is not None and dw != w):
            said = ", ".join(f"{k} = {v}" for k, v in (("width", dw), ("height", dh)) if v is not None)
            raise TofmapError(f"frame is {w}×{h} pixels (width × height), but recording.toml [camera] says "
                              f"{said}", path=self.describe(i), frame=i)

    def describe(self, i: int) -> str:
        """The file holding frame i, for messages."""
        return str(self.path)

    def _read(self, i: int) -> Frame:  # pragma: no cover - abstract
        raise NotImplementedError

    def first_shape(self) -> tuple[int, int] | None:
        """Shape of frame 0 (read once), which every later organised frame must match."""
        if self.expected_shape is None and len(self):
            self.expected_shape = self[0].shape
        return self.expected_shape

    def held_bytes(self) -> int:
        """Bytes of the arrays the source holds (timestamps, memory maps), which pickling it copies."""
        return sum(v.nbytes for v in vars(self).values() if isinstance(v, np.ndarray))


class SelectedFrames(FrameSource):
    """Part of a frame source, KISS-ICP's ``-j``/``-n`` style: frames ``start``,
    ``start + stride``, … of ``source``, at most ``max_frames`` of them, renumbered
    0 … n−1 (frame i here is frame ``source_indices[i]`` of ``source``; messages about
    a file name the source's frame). Other public attributes (e.g. a depth layout's
    ``intrinsics``) are the source's."""

    def __init__(self, source: FrameSource, start: int = 0, max_frames: int | None = None, stride: int = 1):
        n = len(source)
        if start < 0:
            raise TofmapError(f"start frame {start} (--start): frames are counted from 0", path=source.path)
        if start >= n:
            raise TofmapError(f"start frame {start} (--start) is past the last frame, {n - 1} ({n} frames)"
                              if n else f"start frame {start} (--start): the recording has no frames",
                              path=source.path)
        if stride < 1:
            raise TofmapError(f"stride {stride} (--stride): it must be 1 or more (1: every frame)", path=source.path)
        if max_frames is not None and max_frames < 1:
            raise TofmapError(f"at most {max_frames} frames (--max-frames): it must be 1 or more", path=source.path)
        self.source = source
        self.source_indices = np.arange(start, n, stride)[:max_frames]
        self.path = source.path
        self.format_name = source.format_name
        self.declared_shape = source.declared_shape
        self.times_from = source.times_from
        self.timestamps = np.asarray(source.timestamps)[self.source_indices]

    def __getitem__(self, i: int) -> Frame:
        i = frame_index(i, len(self))
        return replace(self.source[int(self.source_indices[i])], index=i)

    def describe(self, i: int) -> str:
        return self.source.describe(int(self.source_indices[i]))

    def first_shape(self) -> tuple[int, int] | None:
        return self.source.first_shape()

    def held_bytes(self) -> int:
        return super().held_bytes() + self.source.held_bytes()

    def __getattr__(self, name: str):
        source = self.__dict__.get("source")  # not set while unpickling
        if name.startswith("_") or source is None:
            raise AttributeError(name)
        return getattr(source, name)
