"""MATLAB v5 ``.mat`` frames as the Royale MATLAB wrapper writes them: variables ``X``,
``Y``, ``Z`` (metres, camera frame C; H × W = 171 × 224 for the Pico Flexx) holding
one frame a file, or H × W × N holding a stack of N frames in one file; optional
``confidence``/``depthConfidence`` and ``amplitude``/``grayValue``/``gray`` of the
same shape. Z = 0 or NaN marks an invalid pixel.

Timestamps (s, camera clock) come from ``frames.txt`` (``t file`` a line, one-frame
files) when the folder has one, else from a variable ``t``, ``time``, ``timestamp``
or ``timestamps`` in each file (a scalar, or N values for a stack), files taken in
name order.

Only variable names and shapes (and the timestamps) are read when the source is
opened. A one-frame file is read when its frame is asked for. scipy reads a v5
``.mat`` variable whole (no memory mapping), so a stacked file's arrays are loaded
when its first frame is asked for and kept until another file is needed; convert
long stacks to the ``npy-stack`` layout. MATLAB v7.3 (HDF5) files are not supported.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import io as sio

from tofmap.errors import TofmapError
from tofmap.read.frames import Frame, FrameSource, normalise_confidence
from tofmap.read.frames_npz import INDEX_NAME, read_frame_index, xyz_from_arrays
from tofmap.read.text import check_regular_file

XYZ_NAMES = ("X", "Y", "Z")
CONFIDENCE_NAMES = ("confidence", "depthConfidence")
AMPLITUDE_NAMES = ("amplitude", "grayValue", "gray")
TIME_NAMES = ("t", "time", "timestamp", "timestamps")

V73_ADVICE = ("MATLAB v7.3 (HDF5) .mat files are not supported; re-save them as v7 in MATLAB "
              "(save(file, 'X', 'Y', 'Z', 't', '-v7')) or convert them to the npy-stack layout")


def _mat(call, path: Path, frame: int | None, **kwargs):
    """Run scipy.io.whosmat/loadmat on ``path`` (a regular file), turning its failures
    into TofmapError."""
    check_regular_file(path, frame)
    try:
        return call(str(path), **kwargs)
    except NotImplementedError:  # scipy's answer to a v7.3 file
        raise TofmapError(V73_ADVICE, path=path, frame=frame) from None
    except FileNotFoundError:
        raise TofmapError("file not found", path=path, frame=frame) from None
    except (OSError, ValueError, TypeError, sio.matlab.MatReadError) as exc:
        raise TofmapError(f"not a readable MATLAB v5 .mat file: {exc}", path=path, frame=frame) from exc


def _first(names, present: dict) -> str | None:
    return next((n for n in names if n in present), None)


class MatFrames(FrameSource):
    """Frames from ``.mat`` files (see the module docstring for the layout)."""

    format_name = "mat"

    def __init__(self, folder: str | Path):
        self.path = Path(folder)
        index = self.path / INDEX_NAME
        listed = index.exists()
        if listed:
            times, names = read_frame_index(index)
            files = [self.path / n for n in names]
        else:
            files = sorted(self.path.glob("*.mat"))
            if not files:
                raise TofmapError(f"no .mat files and no {INDEX_NAME}", path=self.path)
        self._entries: list[tuple[Path, int | None]] = []  # (file, stack slice or None)
        self._names: dict[Path, list[str]] = {}             # variables to load from each file
        file_times = []
        for f in files:
            first = len(self._entries)
            shape, time_name = self._inspect(f, first)
            n = 1 if len(shape) == 2 else shape[2]
            if listed and len(shape) == 3:
                raise TofmapError(f"holds a stack of {n} frames; files listed in {INDEX_NAME} must hold one "
                                  f"frame each (remove {INDEX_NAME} to use the file's own timestamps)",
                                  path=f, frame=first)
            if not listed:
                file_times.append(self._file_times(f, time_name, n, first))
            self._entries.extend((f, None if len(shape) == 2 else k) for k in range(n))
        if listed:
            self.timestamps = times
        else:
            self.timestamps = np.concatenate(file_times) if file_times else np.zeros(0)
            bad = np.flatnonzero(np.diff(self.timestamps) <= 0)
            if len(bad):
                k = int(bad[0]) + 1
                raise TofmapError("frame timestamps are not increasing (files are taken in name order)",
                                  path=self._entries[k][0], frame=k)
        self._cache: tuple[Path, dict] | None = None

    def _inspect(self, f: Path, frame: int) -> tuple[tuple[int, ...], str | None]:
        """Check the variables of ``f`` (names and shapes only); return the frame array
        shape and the name of its timestamp variable (None if absent)."""
        present = {name: shape for name, shape, _ in _mat(sio.whosmat, f, frame)}
        missing = [n for n in XYZ_NAMES if n not in present]
        if missing:
            found = ", ".join(sorted(present)) or "none"
            raise TofmapError(f"missing variable(s) {', '.join(missing)} (found {found})", path=f, frame=frame)
        shape = present["Z"]
        if len(shape) not in (2, 3):
            raise TofmapError(f"'Z' has shape {shape}, expected H × W or H × W × N", path=f, frame=frame)
        wanted = list(XYZ_NAMES)
        for names in (CONFIDENCE_NAMES, AMPLITUDE_NAMES):
            name = _first(names, present)
            if name is not None:
                wanted.append(name)
        for name in wanted:
            if present[name] != shape:
                raise TofmapError(f"'{name}' has shape {present[name]}, expected {shape} like 'Z'",
                                  path=f, frame=frame, field=name)
        if self.expected_shape is None:
            self.expected_shape = shape[:2]
        elif shape[:2] != self.expected_shape:
            raise TofmapError(f"frames are {shape[0]}×{shape[1]}, expected {self.expected_shape[0]}×"
                              f"{self.expected_shape[1]} like the first frame", path=f, frame=frame)
        self._names[f] = wanted
        return shape, _first(TIME_NAMES, present)

    def _file_times(self, f: Path, name: str | None, n: int, frame: int) -> np.ndarray:
        if name is None:
            raise TofmapError(f"no timestamp variable ({', '.join(TIME_NAMES)}) and no {INDEX_NAME} in the folder",
                              path=f, frame=frame)
        t = np.asarray(_mat(sio.loadmat, f, frame, variable_names=[name])[name], dtype=np.float64).ravel()
        if len(t) != n:
            raise TofmapError(f"'{name}' holds {len(t)} timestamps for {n} frame(s)", path=f, frame=frame, field=name)
        if not np.isfinite(t).all():
            raise TofmapError("timestamp is not finite", path=f, frame=frame + int(np.argmin(np.isfinite(t))),
                              field=name)
        return t

    def describe(self, i: int) -> str:
        return str(self._entries[i][0])

    def _arrays(self, f: Path, i: int, stacked: bool) -> dict:
        if stacked and self._cache is not None and self._cache[0] == f:
            return self._cache[1]
        arrays = _mat(sio.loadmat, f, i, variable_names=self._names[f])
        if stacked:
            self._cache = (f, arrays)
        return arrays

    def _read(self, i: int) -> Frame:
        f, k = self._entries[i]
        arrays = self._arrays(f, i, k is not None)
        names = self._names[f]
        take = (lambda a: np.asarray(a)) if k is None else (lambda a: np.asarray(a)[:, :, k])
        xyz = xyz_from_arrays({n: take(arrays[n]) for n in XYZ_NAMES}, str(f), i)
        conf_name, amp_name = _first(CONFIDENCE_NAMES, names), _first(AMPLITUDE_NAMES, names)
        conf = None
        if conf_name is not None:
            conf = take(arrays[conf_name])
            if np.issubdtype(conf.dtype, np.floating) and np.nanmax(conf, initial=0) > 1:
                conf = conf / 255.0  # MATLAB doubles holding Royale's 0-255 confidence
            conf = normalise_confidence(conf)
        amp = None if amp_name is None else take(arrays[amp_name]).astype(np.float32)
        return Frame(i, float(self.timestamps[i]), xyz, conf, amp)
