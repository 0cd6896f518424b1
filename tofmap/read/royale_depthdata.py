"""The Royale MATLAB wrapper's frames as the study saved them, whichever ``.mat`` version
holds them: ``save(file, 'pt_cloud_data', 'N_Frames', 'pico_times')`` where

- ``pt_cloud_data`` is a 1 × N cell array, one ``cameraDevice.getData()`` DepthData
  struct a cell, or an empty cell where the grab timed out. A struct's fields: ``x``,
  ``y``, ``z`` (metres, camera frame C, H × W = 171 × 224, double or single), ``noise``
  (m), ``grayValue`` (uint16), ``depthConfidence`` (uint8, 0 = invalid pixel),
  ``timeStamp`` (µs since the Unix epoch, the camera computer's clock), ``width``,
  ``height`` (pixels), ``exposureTimes`` (µs);
- ``N_Frames`` is the number of grabs (cells);
- ``pico_times`` is N × 2: the study's frame time (s) and the index of the navdata
  sample it matched.

Frame k's time is its ``timeStamp`` × 1e-6 s (camera clock). Empty cells are skipped
and counted. A frame carrying its predecessor's ``timeStamp`` is kept and re-timed
(``retime_repeats``). ``pico_times`` and ``N_Frames`` are checked against the cells and
any disagreement reported; they are not used for timing (tofmap matches frames to the
navdata by time itself). ``noise`` and ``exposureTimes`` are not used.

This module holds what the v5 (``frames_mat``) and v7.3 (``frames_mat73``) readers
share: the struct's checks, its conversion to a Frame, the timing rule and the report.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tofmap.errors import TofmapError
from tofmap.read.frames import Frame, FrameSource, clean_xyz, normalise_confidence
from tofmap.read.report import ReadReport

CELL_VARIABLE = "pt_cloud_data"
COUNT_VARIABLE = "N_Frames"
TIMES_VARIABLE = "pico_times"
#: fields a DepthData struct must have; the per-pixel ones of them and of the optional fields
REQUIRED_FIELDS = ("x", "y", "z", "timeStamp")
PIXEL_FIELDS = ("x", "y", "z", "noise", "grayValue", "depthConfidence")
#: the fields a Frame is made of
FRAME_FIELDS = ("x", "y", "z", "grayValue", "depthConfidence")
#: pico_times seconds further than this from the frame's time are reported (s)
PICO_TIMES_TOLERANCE_S = 1e-3


RRF_ADVICE = ("a Royale recording (.rrf) is pmd's own format and needs pmd's Royale SDK to read: export it to a "
              "layout tofmap reads, in MATLAB with the SDK's wrapper (open the file with its CameraManager as a "
              "camera, grab each frame with cameraDevice.getData() into a cell array pt_cloud_data and "
              "save(file, 'pt_cloud_data', 'N_Frames', 'pico_times', '-v7.3')) or in Python with the SDK's roypy "
              "samples (each frame's points as X, Y, Z in an .npz a frame, listed in frames.txt); see "
              "docs/recording.md")


def matlab_class_name(dtype: np.dtype) -> str:
    """MATLAB's name of a numeric type (double, single, uint8, …)."""
    return {"float64": "double", "float32": "single"}.get(np.dtype(dtype).name, np.dtype(dtype).name)


def cell_name(k: int) -> str:
    """MATLAB's name of cell ``k`` (0-based): ``pt_cloud_data{k + 1}``."""
    return f"{CELL_VARIABLE}{{{k + 1}}}"


def check_depthdata(fields: dict, cell: int, path: Path, frame: int) -> tuple[int, int]:
    """Check one DepthData struct from its field shapes (``fields``: name → MATLAB
    shape, H × W for the pixel fields; ``width``/``height`` may map to their values):
    the required fields are there and every pixel field is H × W like ``z``. Returns
    (H, W)."""
    where = cell_name(cell)
    missing = [n for n in REQUIRED_FIELDS if n not in fields]
    if missing:
        raise TofmapError(f"{where} is a struct without field(s) {', '.join(missing)} (it has "
                          f"{', '.join(sorted(fields)) or 'none'}): not a Royale DepthData struct",
                          path=path, frame=frame)
    shape = tuple(fields["z"])
    if len(shape) != 2 or min(shape) < 1:
        raise TofmapError(f"{where}.z is {'×'.join(map(str, shape)) or 'not an array'}, expected H × W "
                          f"(171 × 224 for the Pico Flexx)", path=path, frame=frame, field="z")
    for name in PIXEL_FIELDS:
        if name in fields and tuple(fields[name]) != shape:
            raise TofmapError(f"{where}.{name} is {'×'.join(map(str, fields[name])) or 'not an array'}, expected "
                              f"{shape[0]}×{shape[1]} like z", path=path, frame=frame, field=name)
    return shape


def check_same_shape(shape: tuple[int, int], first: tuple[int, int] | None, cell: int, path: Path,
                     frame: int) -> tuple[int, int]:
    """Every frame is H × W like the first (``first``; None for the first itself)."""
    if first is not None and shape != first:
        raise TofmapError(f"{cell_name(cell)} is {shape[0]}×{shape[1]}, expected {first[0]}×{first[1]} like the "
                          f"first frame", path=path, frame=frame)
    return shape


def check_size_fields(width, height, shape: tuple[int, int], cell: int, path: Path, frame: int) -> None:
    """``width``/``height`` (None where absent) must agree with the H × W of ``z``."""
    for name, value, size in (("width", width, shape[1]), ("height", height, shape[0])):
        if value is not None and int(value) != size:
            raise TofmapError(f"{cell_name(cell)}.{name} is {int(value)} but z is {shape[0]}×{shape[1]} "
                              f"(H × W; a transposed export?)", path=path, frame=frame, field=name)


def stamp_seconds(value, cell: int, path: Path, frame: int) -> float:
    """A ``timeStamp`` (µs) as seconds; it must be one finite number > 0."""
    v = np.asarray(value, dtype=np.float64).ravel()
    if v.size != 1 or not np.isfinite(v[0]) or v[0] <= 0:
        raise TofmapError(f"{cell_name(cell)}.timeStamp must be one number > 0 (µs), found {v[:3].tolist()}",
                          path=path, frame=frame, field="timeStamp")
    return float(v[0]) * 1e-6


def depthdata_frame(fields: dict, index: int, t: float) -> Frame:
    """The Frame of one DepthData struct's arrays (MATLAB orientation, H × W): x, y, z
    in metres; z = 0, a non-finite point or ``depthConfidence`` 0 is invalid (NaN)."""
    xyz = clean_xyz(np.stack([np.asarray(fields[n], dtype=np.float32) for n in ("x", "y", "z")], axis=-1))
    conf = fields.get("depthConfidence")
    if conf is not None:
        conf = np.asarray(conf)
        xyz[conf == 0] = np.nan
        conf = normalise_confidence(conf)
    amp = fields.get("grayValue")
    return Frame(index, t, xyz, conf, None if amp is None else np.asarray(amp, dtype=np.float32))


def retime_repeats(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Times for frame stamps ``t`` (s) in which a frame may repeat its predecessor's
    stamp: each repeat is placed one median frame period after the frame before it (the
    study's +0.2 s at 5 fps), closer where the next stamp comes sooner, so that a run
    of k repeats is spread evenly before it. Returns (times, indices of the repeats)."""
    t = np.asarray(t, dtype=np.float64)
    out = t.copy()
    repeats = np.flatnonzero(np.diff(t) == 0) + 1
    if not len(repeats):
        return out, repeats
    steps = np.diff(t)[np.diff(t) > 0]
    period = float(np.median(steps))
    k = 0
    while k < len(t):
        j = k
        while j + 1 < len(t) and t[j + 1] == t[k]:
            j += 1
        if j > k:
            room = (t[j + 1] - t[k]) / (j - k + 1) if j + 1 < len(t) else np.inf
            out[k:j + 1] = t[k] + np.arange(j - k + 1) * min(period, room)
        k = j + 1
    return out, repeats


class DepthDataFrames(FrameSource):
    """Frames of the study's ``pt_cloud_data`` (see the module docstring). Subclasses
    call ``_index`` once they know every non-empty cell's stamp and implement
    ``_fields(i)``: frame i's struct arrays, MATLAB orientation. ``report`` holds what
    was skipped, re-timed or disagreed; ``pico_times`` is the file's N × 2 array (or None)."""

    version = ""
    times_from = "DepthData timeStamp (µs, camera clock)"

    @property
    def format_name(self) -> str:
        return f"mat: Royale DepthData cells, MATLAB {self.version}"

    def _index(self, path: Path, cells: list[int], n_cells: int, stamps_s: list[float],
               n_frames, pico_times) -> None:
        """Set ``timestamps``, ``cells`` (cell of each frame) and ``report`` from the
        non-empty ``cells`` (0-based, in order), their stamps (s), the number of cells,
        and the file's ``N_Frames`` and ``pico_times`` (None where absent)."""
        self.path, self.cells, self.report = Path(path), list(cells), ReadReport()
        self.pico_times = None if pico_times is None else np.asarray(pico_times, dtype=np.float64)
        if not cells:
            raise TofmapError(f"{CELL_VARIABLE} holds no frames ({n_cells} cells, all empty)", path=path)
        stamps = np.asarray(stamps_s, dtype=np.float64)
        back = np.flatnonzero(np.diff(stamps) < 0)
        if len(back):
            i = int(back[0]) + 1
            raise TofmapError(f"{cell_name(cells[i])}.timeStamp goes back by {stamps[i - 1] - stamps[i]:.6f} s "
                              f"from {cell_name(cells[i - 1])}'s", path=path, frame=i, field="timeStamp")
        if len(stamps) > 1 and not np.any(np.diff(stamps) > 0):
            raise TofmapError(f"every frame of {CELL_VARIABLE} carries the same timeStamp: the frames cannot "
                              f"be timed", path=path, field="timeStamp")
        self.timestamps, repeats = retime_repeats(stamps)
        empty = sorted(set(range(n_cells)) - set(cells))
        if empty:
            f = self.report.finding("frames", "empty cells skipped", detail="the grab timed out")
            for k in empty:
                f.add(cell_name(k))
        if len(repeats):
            f = self.report.finding("frames", "repeated timeStamps re-timed", detail=(
                "placed one median frame period after the frame before, closer where the next frame "
                "comes sooner"))
            for i in repeats:
                f.add(f"frame {i} ({cell_name(cells[i])})")
        self._check_count(n_frames, n_cells)
        self._check_pico_times(n_cells)

    def _check_count(self, n_frames, n_cells: int) -> None:
        if n_frames is None:
            return
        n = np.asarray(n_frames, dtype=np.float64).ravel()
        if n.size != 1 or n[0] != n_cells:
            self.report.add("frames", f"{COUNT_VARIABLE} disagreements", COUNT_VARIABLE,
                            detail=f"{COUNT_VARIABLE} = {n[:3].tolist()}, {CELL_VARIABLE} holds {n_cells} cells")

    def _check_pico_times(self, n_cells: int) -> None:
        """Report frames whose pico_times seconds differ from their time, after removing
        the first frame's difference (pico_times may count from the recording start)."""
        p = self.pico_times
        if p is None:
            return
        if p.ndim != 2 or p.shape != (n_cells, 2):
            self.report.add("frames", f"{TIMES_VARIABLE} not checked", TIMES_VARIABLE,
                            detail=f"it is {'×'.join(map(str, p.shape))}, expected {n_cells}×2")
            self.pico_times = None
            return
        seconds = p[self.cells, 0]
        diff = (seconds - seconds[0]) - (self.timestamps - self.timestamps[0])
        off = np.flatnonzero(~(np.abs(diff) <= PICO_TIMES_TOLERANCE_S))
        if len(off):
            f = self.report.finding("frames", f"frames whose {TIMES_VARIABLE} differ from timeStamp", detail=(
                f"largest {np.nanmax(np.abs(diff)):.3f} s, relative to the first frame; timeStamp is used"))
            for i in off:
                f.add(f"frame {i}")

    def describe(self, i: int) -> str:
        return str(self.path)

    def _fields(self, i: int) -> dict:  # pragma: no cover - abstract
        raise NotImplementedError

    def _read(self, i: int) -> Frame:
        return depthdata_frame(self._fields(i), i, float(self.timestamps[i]))
