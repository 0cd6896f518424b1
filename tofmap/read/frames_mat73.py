"""The study's Royale frames (``tofmap.read.royale_depthdata``) in a MATLAB v7.3 file,
read with h5py one frame at a time.

A v7.3 ``.mat`` is an HDF5 file behind a 512-byte user block (MATLAB's text header).
Each variable is a root dataset or group whose ``MATLAB_class`` attribute names its
class; an array is stored with its dimensions reversed (MATLAB is column-major), so
an H × W matrix is read transposed back; an empty array holds its dimensions and has
``MATLAB_empty`` = 1; a cell array is a dataset of object references into ``#refs#``;
a struct is a group with a ``MATLAB_fields`` attribute and a dataset a field.

Opening reads the cell references, every struct's field names and shapes, and its
``timeStamp``, ``width`` and ``height`` (a few bytes a cell); a frame's pixel arrays are
read when the frame is asked for. The file stays open while the source is used (it is
reopened after pickling, e.g. in a frame-preparation worker process).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tofmap.errors import TofmapError
from tofmap.read.royale_depthdata import (CELL_VARIABLE, COUNT_VARIABLE, FRAME_FIELDS, TIMES_VARIABLE,
                                          DepthDataFrames, cell_name, check_depthdata, check_same_shape,
                                          check_size_fields, stamp_seconds)
from tofmap.text import check_regular_file

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
#: where HDF5 looks for its superblock: byte 0, then 512, 1024, 2048 … (MATLAB's is at 512)
SUPERBLOCK_OFFSETS = (0, 512, 1024, 2048)


def is_mat73(path: str | Path) -> bool:
    """Whether ``path`` starts like an HDF5 file (a MATLAB v7.3 ``.mat``): the HDF5
    signature at one of the superblock offsets. Reads 2 KB."""
    try:
        with open(path, "rb") as fh:
            head = fh.read(SUPERBLOCK_OFFSETS[-1] + len(HDF5_SIGNATURE))
    except OSError:
        return False
    return any(head[o:o + len(HDF5_SIGNATURE)] == HDF5_SIGNATURE for o in SUPERBLOCK_OFFSETS)


def open_mat73(path: str | Path):
    """The v7.3 file ``path`` open read-only (an h5py File), or a TofmapError naming it."""
    import h5py

    check_regular_file(path)
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise TofmapError(f"not a readable MATLAB v7.3 (HDF5) file: {exc}", path=path) from None


def matlab_class(obj) -> str:
    """The ``MATLAB_class`` attribute of an HDF5 object ('' when it has none)."""
    value = obj.attrs.get("MATLAB_class", b"")
    return value.decode() if isinstance(value, bytes) else str(value)


def matlab_shape(ds) -> tuple[int, ...]:
    """The MATLAB dimensions of a dataset: its HDF5 shape reversed, or the dimensions an
    empty array stores."""
    if ds.attrs.get("MATLAB_empty", 0):
        return tuple(int(d) for d in np.asarray(ds[()]).ravel()) or (0, 0)
    return tuple(reversed(ds.shape))


def read_matlab_array(ds) -> np.ndarray:
    """A numeric MATLAB array from its dataset, in MATLAB's orientation."""
    if ds.attrs.get("MATLAB_empty", 0):
        return np.zeros(matlab_shape(ds))
    return np.transpose(ds[()])


def struct_field_names(group) -> list[str]:
    """A struct group's field names: its ``MATLAB_fields`` attribute (each name an array
    of characters), else its members."""
    fields = group.attrs.get("MATLAB_fields")
    if fields is None:
        return list(group.keys())
    return [b"".join(np.asarray(f).ravel()).decode() for f in fields]


class Mat73RoyaleFrames(DepthDataFrames):
    """The study's ``pt_cloud_data`` in a MATLAB v7.3 file, read a frame at a time."""

    version = "v7.3"

    def __init__(self, path: str | Path):
        path = Path(path)
        self._file = open_mat73(path)
        try:
            self._open_cells(self._file, path)
        except OSError as exc:  # HDF5's answer to a file cut short or damaged inside
            self._file.close()
            raise TofmapError(f"not a readable MATLAB v7.3 (HDF5) file: {exc}", path=path) from None
        except BaseException:
            self._file.close()
            raise

    def _open_cells(self, f, path: Path) -> None:
        """Check every cell and read its stamp (see the module docstring)."""
        import h5py

        if CELL_VARIABLE not in f:
            found = ", ".join(k for k in f.keys() if not k.startswith("#")) or "none"
            raise TofmapError(f"no variable {CELL_VARIABLE} (found {found}); tofmap reads a MATLAB v7.3 file that "
                              f"holds the study's {CELL_VARIABLE} cells of DepthData structs: re-save X, Y, Z as "
                              f"v7 (save(file, 'X', 'Y', 'Z', 't', '-v7'))", path=path)
        cells_ds = f[CELL_VARIABLE]
        if not isinstance(cells_ds, h5py.Dataset) or h5py.check_dtype(ref=cells_ds.dtype) is not h5py.Reference:
            raise TofmapError(f"{CELL_VARIABLE} is a {matlab_class(cells_ds) or 'non-cell'} variable, expected a "
                              f"1 × N cell array of DepthData structs", path=path, field=CELL_VARIABLE)
        refs = np.asarray(cells_ds[()]).ravel()  # reversed dimensions, C order = MATLAB's column order
        self._names, cells, stamps = [], [], []
        for k, ref in enumerate(refs):
            frame = len(cells)
            group = self._cell(f, ref, k, path, frame)
            if group is None:
                continue
            fields = {name: (matlab_shape(group[name]) if isinstance(group[name], h5py.Dataset) else ())
                      for name in struct_field_names(group) if name in group}
            self.expected_shape = check_same_shape(check_depthdata(fields, k, path, frame), self.expected_shape,
                                                   k, path, frame)
            shape = self.expected_shape
            size = {n: self._scalar(group, n, k, path, frame) for n in ("width", "height") if n in fields}
            check_size_fields(size.get("width"), size.get("height"), shape, k, path, frame)
            stamps.append(stamp_seconds(self._scalar(group, "timeStamp", k, path, frame), k, path, frame))
            self._names.append((group.name, [n for n in FRAME_FIELDS if n in fields]))
            cells.append(k)
        n_frames = self._scalar(f, COUNT_VARIABLE, None, path, None) if COUNT_VARIABLE in f else None
        pico_times = read_matlab_array(f[TIMES_VARIABLE]) if TIMES_VARIABLE in f else None
        self._index(path, cells, len(refs), stamps, n_frames, pico_times)

    @staticmethod
    def _cell(f, ref, k: int, path: Path, frame: int):
        """The struct group cell ``k`` refers to; None for an empty cell."""
        import h5py

        if not ref:
            raise TofmapError(f"{cell_name(k)} is a null reference", path=path, frame=frame)
        try:
            obj = f[ref]
        except (KeyError, ValueError, OSError) as exc:
            raise TofmapError(f"{cell_name(k)} cannot be read: {exc}", path=path, frame=frame) from None
        if isinstance(obj, h5py.Dataset):
            if obj.attrs.get("MATLAB_empty", 0) or obj.size == 0:
                return None
            shape = "×".join(map(str, matlab_shape(obj)))
            raise TofmapError(f"{cell_name(k)} is a {shape} {matlab_class(obj) or 'numeric'} array, not a "
                              f"DepthData struct", path=path, frame=frame)
        if matlab_class(obj) != "struct":
            raise TofmapError(f"{cell_name(k)} is a {matlab_class(obj) or 'group'}, not a DepthData struct",
                              path=path, frame=frame)
        return obj

    @staticmethod
    def _scalar(group, name: str, k: int | None, path: Path, frame: int | None):
        where = name if k is None else f"{cell_name(k)}.{name}"
        try:
            value = read_matlab_array(group[name])
        except (AttributeError, KeyError, OSError, TypeError, ValueError) as exc:
            raise TofmapError(f"{where} cannot be read: {exc}", path=path, frame=frame, field=name) from None
        if value.size != 1 or value.dtype.kind not in "iuf":
            raise TofmapError(f"{where} must be one number, found a {'×'.join(map(str, value.shape))} "
                              f"{value.dtype} array", path=path, frame=frame, field=name)
        return value.ravel()[0]

    def _handle(self):
        if self._file is None:
            self._file = open_mat73(self.path)
        return self._file

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_file"] = None
        return state

    def _fields(self, i: int) -> dict:
        name, pixel_fields = self._names[i]
        group = self._handle()[name]
        try:
            return {n: read_matlab_array(group[n]) for n in pixel_fields}
        except (KeyError, OSError, ValueError) as exc:
            raise TofmapError(f"{cell_name(self.cells[i])} cannot be read: {exc}", path=self.path,
                              frame=i) from None
