"""MATLAB ``.mat`` frames as the Royale MATLAB wrapper gives them, in two layouts:

- the study's save of ``cameraDevice.getData()`` structs: ``pt_cloud_data`` (a cell
  array of DepthData structs), ``N_Frames``, ``pico_times`` in one file
  (``tofmap.read.royale_depthdata``), MATLAB v5/v7 (``RoyaleMatFrames``, here) or v7.3
  (HDF5, ``tofmap.read.frames_mat73``); ``open_mat_frames`` picks the reader;
- variables ``X``, ``Y``, ``Z`` (metres, camera frame C; H × W = 171 × 224 for the
  Pico Flexx) holding one frame a file, or H × W × N holding a stack of N frames in one
  file; optional ``confidence``/``depthConfidence`` and ``amplitude``/``grayValue``/``gray``
  of the same shape. Z = 0 or NaN marks an invalid pixel (``MatFrames``, v5/v7 only).

``MatFrames`` timestamps (s, camera clock) come from ``frames.txt`` (``t file`` a line,
one-frame files) when the folder has one, else from a variable ``t``, ``time``,
``timestamp`` or ``timestamps`` in each file (a scalar, or N values for a stack), files
taken in name order.

scipy reads a v5 ``.mat`` variable whole (no memory mapping). ``MatFrames`` reads only
variable names and shapes (and the timestamps) when opened, a one-frame file when its
frame is asked for, and a stacked file's arrays when its first frame is asked for (kept
until another file is needed). ``RoyaleMatFrames`` reads ``pt_cloud_data`` whole when
opened and holds its frames as float32 (~0.6 MB a 224 × 171 frame); long recordings
stream from a v7.3 file instead.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import io as sio

from tofmap.errors import TofmapError
from tofmap.read.frames import Frame, FrameSource, normalise_confidence
from tofmap.read.frames_npz import INDEX_NAME, read_frame_index, xyz_from_arrays
from tofmap.read.frames_mat73 import Mat73RoyaleFrames, is_mat73
from tofmap.read.royale_depthdata import (CELL_VARIABLE, COUNT_VARIABLE, FRAME_FIELDS, TIMES_VARIABLE,
                                          DepthDataFrames, cell_name, check_depthdata, check_same_shape,
                                          check_size_fields, matlab_class_name, stamp_seconds)
from tofmap.text import check_regular_file

XYZ_NAMES = ("X", "Y", "Z")
CONFIDENCE_NAMES = ("confidence", "depthConfidence")
AMPLITUDE_NAMES = ("amplitude", "grayValue", "gray")
TIME_NAMES = ("t", "time", "timestamp", "timestamps")

V73_ADVICE = ("MATLAB v7.3 (HDF5) .mat files are not supported; re-save them as v7 in MATLAB "
              "(save(file, 'X', 'Y', 'Z', 't', '-v7')) or convert them to the npy-stack layout "
              f"(a v7.3 file holding {CELL_VARIABLE}, the study's DepthData cells, is read)")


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

    def __init__(self, folder: str | Path, files: list[Path] | None = None):
        """The frames of ``folder``'s ``.mat`` files, or of the given ``files`` in it."""
        self.path = Path(folder)
        index = self.path / INDEX_NAME
        listed = files is None and index.exists()
        if listed:
            times, names = read_frame_index(index)
            files = [self.path / n for n in names]
        elif files is None:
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


class RoyaleMatFrames(DepthDataFrames):
    """The study's ``pt_cloud_data`` in a MATLAB v5/v7 file: read whole when opened (scipy
    reads a v5 variable whole), every cell checked, the frames held as float32."""

    version = "v5"

    def __init__(self, path: str | Path):
        path = Path(path)
        m = _mat(sio.loadmat, path, None, variable_names=[CELL_VARIABLE, COUNT_VARIABLE, TIMES_VARIABLE])
        if CELL_VARIABLE not in m:
            raise TofmapError(f"no variable {CELL_VARIABLE}", path=path)
        cells_var = m.pop(CELL_VARIABLE)
        if cells_var.dtype != object:
            raise TofmapError(f"{CELL_VARIABLE} is a {cells_var.dtype} array, expected a 1 × N cell array of "
                              f"DepthData structs", path=path, field=CELL_VARIABLE)
        structs, cells, stamps, fields = [], [], [], None
        for k, cell in enumerate(cells_var.ravel(order="F")):
            frame = len(cells)
            s = self._struct(cell, k, path, frame)
            if s is None:
                continue
            shapes = {n: v.shape for n, v in s.items()}
            self.expected_shape = check_same_shape(check_depthdata(shapes, k, path, frame), self.expected_shape,
                                                   k, path, frame)
            check_size_fields(self._number(s, "width", k, path, frame), self._number(s, "height", k, path, frame),
                              self.expected_shape, k, path, frame)
            mine = [n for n in FRAME_FIELDS if n in shapes]
            if fields is not None and mine != fields:
                raise TofmapError(f"{cell_name(k)} has the fields {', '.join(mine)}, unlike "
                                  f"{cell_name(cells[0])} ({', '.join(fields)})", path=path, frame=frame)
            fields = mine
            stamps.append(stamp_seconds(s["timeStamp"], k, path, frame))
            structs.append(s)
            cells.append(k)
        self._index(path, cells, cells_var.size, stamps, m.get(COUNT_VARIABLE), m.get(TIMES_VARIABLE))
        self._hold(structs, fields)

    @staticmethod
    def _struct(cell, k: int, path: Path, frame: int):
        """The DepthData struct of one cell (a record of its fields), or None when empty."""
        if cell.size == 0:
            return None
        if cell.dtype.names is None or cell.size != 1:
            what = (f"{'×'.join(map(str, cell.shape))} struct array" if cell.dtype.names else
                    f"{'×'.join(map(str, cell.shape))} "
                    f"{'cell' if cell.dtype == object else matlab_class_name(cell.dtype)} array")
            raise TofmapError(f"{cell_name(k)} is a {what}, not a DepthData struct", path=path, frame=frame)
        record = cell.ravel()[0]
        return {n: np.asarray(record[n]) for n in cell.dtype.names}

    @staticmethod
    def _number(s: dict, name: str, k: int, path: Path, frame: int):
        if name not in s:
            return None
        value = s[name]
        if value.size != 1 or value.dtype.kind not in "iuf":
            raise TofmapError(f"{cell_name(k)}.{name} must be one number, found a "
                              f"{'×'.join(map(str, value.shape))} {value.dtype} array", path=path, frame=frame,
                              field=name)
        return value.ravel()[0]

    def _hold(self, structs: list[dict], fields: list[str]) -> None:
        """Keep the frames as one float32 (N, H, W, 3) array of x, y, z and the optional
        grayValue and depthConfidence as (N, H, W) arrays of their own type."""
        n, (h, w) = len(structs), self.expected_shape
        self._xyz = np.empty((n, h, w, 3), np.float32)
        for i, s in enumerate(structs):
            for c, name in enumerate(("x", "y", "z")):
                self._xyz[i, ..., c] = s[name]
        self._extra = {name: np.stack([s[name] for s in structs]) for name in fields if name not in ("x", "y", "z")}

    def _fields(self, i: int) -> dict:
        xyz = self._xyz[i]
        return {"x": xyz[..., 0], "y": xyz[..., 1], "z": xyz[..., 2], **{n: a[i] for n, a in self._extra.items()}}


def holds_depthdata(path: Path) -> bool:
    """Whether the ``.mat`` file ``path`` holds the study's ``pt_cloud_data`` (a v7.3 file
    is taken to: its reader says so if it does not)."""
    if is_mat73(path):
        return True
    try:
        return CELL_VARIABLE in {name for name, *_ in sio.whosmat(str(path))}
    except Exception:  # not a .mat file: MatFrames names what is wrong
        return False


def open_mat_frames(path: str | Path) -> FrameSource:
    """The frames of a ``.mat`` file or of a folder of them (see the module docstring):
    the study's DepthData cells (v5 or v7.3) from a file, or from a folder holding one
    ``.mat`` file and no ``frames.txt``; otherwise ``X``/``Y``/``Z`` files."""
    path = Path(path)
    if path.is_file():
        if holds_depthdata(path):
            return Mat73RoyaleFrames(path) if is_mat73(path) else RoyaleMatFrames(path)
        return MatFrames(path.parent, files=[path])
    mats = sorted(path.glob("*.mat"))
    if not (path / INDEX_NAME).exists() and mats and holds_depthdata(mats[0]):
        if len(mats) > 1:
            raise TofmapError(f"holds {len(mats)} .mat files and {mats[0].name} holds {CELL_VARIABLE}: give the "
                              f"recording as that file", path=path)
        return open_mat_frames(mats[0])
    return MatFrames(path)
