"""Write frames in the study's exact MATLAB layout (``tofmap.read.royale_depthdata``): what
``save(file, 'pt_cloud_data', 'N_Frames', 'pico_times')`` writes after a grab loop of
``cameraDevice.getData()``, as MATLAB v5/v7 (scipy) or v7.3 (HDF5, h5py, laid out as
MATLAB writes it: the 512-byte text header, ``MATLAB_class`` attributes, dimensions
reversed, cells as references into ``#refs#``, structs as groups with ``MATLAB_fields``).

Each frame becomes a DepthData struct: x, y, z (metres, camera frame C, 0 where invalid),
noise (m, 0.5 % of z: tofmap does not use it), grayValue (uint16, the amplitude; 0 for a
frame without one), depthConfidence (uint8, 0 = invalid, so a valid point of confidence 0
is written as 1), timeStamp (µs, uint64), width, height (uint16) and exposureTimes
(uint32, µs). The grab loop's quirks can be written too: empty cells where
a grab timed out and frames repeating their predecessor's timeStamp. ``pico_times``
holds the study's patched time (a repeated stamp moved +0.2 s after the frame before)
and the 1-based index of the nearest navdata sample (0 without navdata; 0 0 for an
empty cell).
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Iterable

import numpy as np
from scipy import io as sio

from tofmap.atomic import atomic_path
from tofmap.errors import TofmapError
from tofmap.read.frames import Frame
from tofmap.read.royale_depthdata import CELL_VARIABLE, COUNT_VARIABLE, TIMES_VARIABLE

VERSIONS = ("v5", "v7.3")
#: the study's patch of a repeated stamp (s)
STUDY_REPEAT_STEP_S = 0.2
EXPOSURE_TIMES_US = (200, 1000)
_MATLAB_CLASS = {np.dtype(np.float64): "double", np.dtype(np.float32): "single", np.dtype(np.uint8): "uint8",
                 np.dtype(np.uint16): "uint16", np.dtype(np.uint32): "uint32", np.dtype(np.uint64): "uint64"}
_REF_LETTERS = "abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ"


def depthdata_struct(frame: Frame, stamp_us: int, precision: str = "single") -> dict:
    """One frame as a DepthData struct (field → array, MATLAB orientation H × W);
    ``precision`` 'single' or 'double' for x, y, z and noise."""
    dtype = {"single": np.float32, "double": np.float64}[precision]
    xyz = np.asarray(frame.xyz, dtype=np.float64)
    valid = np.isfinite(xyz).all(axis=-1) & (xyz[..., 2] > 0)
    h, w = valid.shape
    conf = np.ones((h, w)) if frame.confidence is None else np.nan_to_num(frame.confidence)
    gray = np.zeros((h, w)) if frame.amplitude is None else np.nan_to_num(frame.amplitude)
    out = {c: np.where(valid, xyz[..., k], 0).astype(dtype) for k, c in enumerate("xyz")}
    out["noise"] = (0.005 * out["z"]).astype(dtype)
    out["grayValue"] = np.clip(np.round(gray), 0, 65535).astype(np.uint16)
    out["depthConfidence"] = np.where(valid, np.clip(np.round(conf * 255), 1, 255), 0).astype(np.uint8)
    out["timeStamp"] = np.array([[stamp_us]], dtype=np.uint64)
    out["width"], out["height"] = np.array([[w]], np.uint16), np.array([[h]], np.uint16)
    out["exposureTimes"] = np.array([EXPOSURE_TIMES_US], dtype=np.uint32)
    return out


def study_cells(frames: Iterable[Frame], navdata_t: np.ndarray | None = None, timeouts: Iterable[int] = (),
                repeats: Iterable[int] = (), precision: str = "single") -> tuple[list, np.ndarray]:
    """The cells and ``pico_times`` of a grab loop over ``frames``: ``timeouts`` are the
    cell positions (0-based) left empty, ``repeats`` the frames (0-based) stamped with
    their predecessor's timeStamp. Returns (cells: DepthData dict or None, pico_times N × 2)."""
    frames = list(frames)
    timeouts, repeats = set(timeouts), set(repeats)
    if any(not 0 <= k < len(frames) + len(timeouts) for k in timeouts):
        raise TofmapError(f"timed-out cells must lie in 0–{len(frames) + len(timeouts) - 1}")
    stamps = [int(round(f.t * 1e6)) for f in frames]
    for i in sorted(repeats):
        if i == 0:
            raise TofmapError("the first frame cannot repeat a predecessor's stamp")
        stamps[i] = stamps[i - 1]
    cells, rows, k, patched = [], [], 0, None
    for _ in range(len(frames) + len(timeouts)):
        if len(cells) in timeouts:
            cells.append(None)
            rows.append((0.0, 0.0))
            continue
        t = stamps[k] * 1e-6
        patched = patched + STUDY_REPEAT_STEP_S if k in repeats else t
        nearest = 0 if navdata_t is None else int(np.argmin(np.abs(np.asarray(navdata_t) - patched))) + 1
        cells.append(depthdata_struct(frames[k], stamps[k], precision))
        rows.append((patched, float(nearest)))
        k += 1
    return cells, np.asarray(rows, dtype=np.float64)


def write_royale_mat(path: str | Path, cells: list, pico_times: np.ndarray, version: str = "v7.3") -> Path:
    """Write ``pt_cloud_data`` (``cells``: DepthData dicts, None for an empty cell, or a
    plain numeric array: a malformed file), ``N_Frames`` and ``pico_times`` to the
    ``.mat`` file ``path`` atomically."""
    if version not in VERSIONS:
        raise TofmapError(f"unknown MATLAB file version '{version}'; known: {', '.join(VERSIONS)}")
    path = Path(path)
    with atomic_path(path) as tmp:
        (_write_v5 if version == "v5" else _write_v73)(tmp, cells, np.asarray(pico_times, dtype=np.float64))
    return path


def _write_v5(path: Path, cells: list, pico_times: np.ndarray) -> None:
    var = np.empty((1, len(cells)), dtype=object)
    for k, cell in enumerate(cells):
        if cell is None or isinstance(cell, np.ndarray):
            var[0, k] = np.zeros((0, 0)) if cell is None else cell
            continue
        struct = np.empty((1, 1), dtype=[(name, object) for name in cell])
        for name, value in cell.items():
            struct[0, 0][name] = value
        var[0, k] = struct
    with open(path, "wb") as fh:
        sio.savemat(fh, {CELL_VARIABLE: var, COUNT_VARIABLE: float(len(cells)), TIMES_VARIABLE: pico_times},
                    do_compression=True)


def _ref_name(k: int) -> str:
    """MATLAB's names in ``#refs#``: a, b, …, z, A, …, Z, ba, bb, … ('a' is its canonical empty)."""
    name = ""
    while True:
        k, r = divmod(k, len(_REF_LETTERS))
        name = _REF_LETTERS[r] + name
        if k == 0:
            return name


def _matlab_header() -> bytes:
    """MATLAB's 128-byte v7.3 header (text, subsystem offset, version 0x0200, 'IM'),
    which opens the HDF5 user block."""
    text = ("MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: "
            + time.strftime("%a %b %d %H:%M:%S %Y", time.gmtime()) + " HDF5 schema 1.00 .")
    return text.encode("ascii").ljust(116, b" ") + b"\0" * 8 + b"\x00\x02IM"


def _dataset(parent, name: str, value) -> None:
    """A numeric MATLAB array, dimensions reversed, with its MATLAB_class."""
    value = np.asarray(value)
    if value.ndim < 2:
        value = value.reshape(1, -1)
    data = np.transpose(value)
    big = data.size >= 1024
    ds = parent.create_dataset(name, data=data, chunks=data.shape if big else None,
                               compression="gzip" if big else None, compression_opts=3 if big else None)
    ds.attrs.create("MATLAB_class", np.bytes_(_MATLAB_CLASS[value.dtype]))


def _empty(parent, name: str, matlab_class: str = "double") -> None:
    ds = parent.create_dataset(name, data=np.zeros(2, dtype=np.uint64))
    ds.attrs.create("MATLAB_class", np.bytes_(matlab_class))
    ds.attrs.create("MATLAB_empty", np.uint8(1))


def _write_v73(path: Path, cells: list, pico_times: np.ndarray) -> None:
    import h5py

    with h5py.File(path, "w", userblock_size=512) as f:
        refs = f.create_group("#refs#")
        _empty(refs, _ref_name(0), "canonical empty")
        var = f.create_dataset(CELL_VARIABLE, shape=(len(cells), 1), dtype=h5py.ref_dtype)
        var.attrs.create("MATLAB_class", np.bytes_("cell"))
        for k, cell in enumerate(cells):
            name = _ref_name(k + 1)
            if cell is None:
                _empty(refs, name)
            elif isinstance(cell, np.ndarray):
                _dataset(refs, name, cell)
            else:
                group = refs.create_group(name)
                group.attrs.create("MATLAB_class", np.bytes_("struct"))
                group.attrs.create("MATLAB_fields", [np.array(list(n), dtype="S1") for n in cell],
                                   dtype=h5py.vlen_dtype(np.dtype("S1")))
                for field, value in cell.items():
                    _dataset(group, field, value)
            var[k, 0] = refs[name].ref
        _dataset(f, COUNT_VARIABLE, np.array([[float(len(cells))]]))
        _dataset(f, TIMES_VARIABLE, pico_times)
    with open(path, "r+b") as fh:
        fh.write(_matlab_header())
