"""tofmap's own frame layout: ``frames/frames.txt`` (``t file`` a line) and one ``.npz``
a frame holding ``xyz`` (H, W, 3) in metres, camera frame C, or ``X``, ``Y``, ``Z``
(H, W) each; optional ``confidence`` and ``amplitude`` (H, W).

``xyz`` may be stored as integers with a float ``xyz_scale`` (metres per unit), e.g.
int16 millimetres with ``xyz_scale = 0.001``, which compresses well. A pinhole frame
may instead hold ``depth`` (H, W) — Z in metres, or integers with ``depth_scale``
(metres per unit) — and ``intrinsics`` = [fx, fy, cx, cy] (pixels), from which xyz is
back-projected: a third of the size. Invalid pixels are stored as Z = 0 (or NaN)
and read as NaN.
"""
from __future__ import annotations

import difflib
import io
import zipfile
import zlib
from pathlib import Path

import numpy as np

from tofmap.atomic import atomic_path, atomic_write_text
from tofmap.errors import TofmapError
from tofmap.read.frames import Frame, FrameSource, clean_xyz, normalise_confidence
from tofmap.read.paths import inside
from tofmap.read.pinhole import pixel_rays
from tofmap.text import check_regular_file, read_text

INDEX_NAME = "frames.txt"
#: the arrays a frame file may hold
ARRAY_NAMES = ("xyz", "xyz_scale", "X", "Y", "Z", "depth", "depth_scale", "intrinsics", "confidence", "amplitude")
_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")
_ZIP_ERRORS = (OSError, ValueError, EOFError, RuntimeError, NotImplementedError, zipfile.BadZipFile, zlib.error)


def parse_timestamp(text: str, path: Path, lineno: int) -> float:
    """A frame list's timestamp field (s), or a TofmapError naming the line."""
    try:
        t = float(text)
    except ValueError:
        raise TofmapError(f"timestamp '{text}' is not a number", path=path, line=lineno) from None
    if not np.isfinite(t):
        raise TofmapError("timestamp is not finite", path=path, line=lineno)
    return t


def read_frame_index(index: Path) -> tuple[np.ndarray, list[str]]:
    """Read a ``t name`` list ('#' comments), as TUM's depth.txt and tofmap's frames.txt;
    every name must lie inside the list's folder (``tofmap.read.paths.inside``)."""
    times, names = [], []
    text = read_text(index)
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 2:
            raise TofmapError(f"expected 't file', found {len(parts)} fields", path=index, line=lineno)
        times.append(parse_timestamp(parts[0], index, lineno))
        inside(index.parent, parts[1], index, lineno)
        names.append(parts[1])
    t = np.asarray(times, dtype=np.float64)
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        k = int(np.argmax(np.diff(t) <= 0)) + 1
        raise TofmapError(f"frame timestamps are not increasing at frame {k}", path=index, frame=k)
    return t, names


def load_npz(path: str | Path, frame: int | None = None) -> dict[str, np.ndarray]:
    """Every array of an ``.npz`` file, read strictly: each member whole (its CRC-32
    checked), holding exactly one ``.npy`` array of numbers (no pickled objects)."""
    check_regular_file(path, frame)
    with open(path, "rb") as fh:
        if fh.read(4) not in _ZIP_MAGIC:
            raise TofmapError("not an .npz frame file (it does not start like a zip archive)", path=path, frame=frame)
    arrays = {}
    try:
        with zipfile.ZipFile(path) as zf:
            for info in zf.infolist():
                name = info.filename.removesuffix(".npy")
                buf = io.BytesIO(zf.read(info))
                try:
                    arrays[name] = np.lib.format.read_array(buf, allow_pickle=False)
                except ValueError as exc:
                    objects = "allow_pickle" in str(exc)
                    raise ValueError(f"array '{name}' " + ("holds Python objects, not numbers" if objects else
                                                           f"is not a .npy array: {exc}")) from None
                if buf.tell() != len(buf.getbuffer()):
                    raise ValueError(f"array '{name}' has {len(buf.getbuffer()) - buf.tell()} bytes after its data")
    except _ZIP_ERRORS as exc:
        raise TofmapError(f"not an .npz frame file ({exc})", path=path, frame=frame) from None
    return arrays


def check_frame_arrays(arrays: dict, where: str, frame: int) -> None:
    """Refuse an array a frame file may not hold (naming the closest allowed one), or
    one that does not hold numbers."""
    for name in arrays:
        if name not in ARRAY_NAMES:
            match = difflib.get_close_matches(name, ARRAY_NAMES, n=1)
            hint = f" (did you mean '{match[0]}'?)" if match else f"; allowed: {', '.join(ARRAY_NAMES)}"
            raise TofmapError(f"unknown array '{name}'{hint}", path=where, frame=frame)
        if arrays[name].dtype.kind not in "iuf":
            raise TofmapError(f"array '{name}' holds {arrays[name].dtype}, expected numbers", path=where, frame=frame)


def _scale(arrays, key: str, where: str, frame: int) -> np.float32:
    """A scale factor array (metres per unit): one finite positive number."""
    scale = np.asarray(arrays[key])
    if scale.size != 1 or not np.isfinite(scale).all() or not float(scale.ravel()[0]) > 0:
        raise TofmapError(f"'{key}' must be one finite number > 0 (metres per unit), found {scale.ravel()[:4]}",
                          path=where, frame=frame)
    return np.float32(scale.ravel()[0])


def _image(arrays, key: str, shape: tuple[int, int], where: str, frame: int) -> np.ndarray | None:
    """An optional per-pixel array (``confidence``, ``amplitude``), which must be (H, W)."""
    if key not in arrays:
        return None
    arr = np.asarray(arrays[key])
    if arr.shape != shape:
        raise TofmapError(f"'{key}' has shape {arr.shape}, expected {shape} like the frame's points",
                          path=where, frame=frame)
    return arr


def xyz_from_arrays(arrays, where: str, frame: int) -> np.ndarray:
    """(H, W, 3) float32 metres from an ``xyz`` array (with optional ``xyz_scale``) or
    from ``X``, ``Y``, ``Z``; invalid pixels become NaN."""
    keys = set(arrays.keys()) if hasattr(arrays, "keys") else set(arrays)
    if "depth" in keys and "xyz" not in keys:
        return _xyz_from_depth(arrays, keys, where, frame)
    if "xyz" in keys:
        xyz = np.asarray(arrays["xyz"])
        if xyz.ndim != 3 or xyz.shape[2] != 3:
            raise TofmapError(f"'xyz' has shape {xyz.shape}, expected (H, W, 3)", path=where, frame=frame)
    elif {"X", "Y", "Z"} <= keys:
        parts = [np.asarray(arrays[k]) for k in ("X", "Y", "Z")]
        if parts[0].ndim != 2 or any(p.shape != parts[0].shape for p in parts):
            raise TofmapError(f"X, Y, Z must be equal (H, W) arrays, found {[p.shape for p in parts]}",
                              path=where, frame=frame)
        xyz = np.stack(parts, axis=-1)
    else:
        raise TofmapError(f"no 'xyz' or 'X','Y','Z' arrays (found {sorted(keys)})", path=where, frame=frame)
    if np.issubdtype(xyz.dtype, np.integer):
        if "xyz_scale" not in keys:
            raise TofmapError("integer 'xyz' needs 'xyz_scale' (metres per unit)", path=where, frame=frame)
        xyz = xyz.astype(np.float32) * _scale(arrays, "xyz_scale", where, frame)
    return clean_xyz(xyz)


def _xyz_from_depth(arrays, keys: set, where: str, frame: int) -> np.ndarray:
    depth = np.asarray(arrays["depth"])
    if depth.ndim != 2:
        raise TofmapError(f"'depth' has shape {depth.shape}, expected (H, W)", path=where, frame=frame)
    if "intrinsics" not in keys:
        raise TofmapError("'depth' needs 'intrinsics' = [fx, fy, cx, cy]", path=where, frame=frame)
    intr = np.asarray(arrays["intrinsics"], dtype=float).ravel()
    if intr.shape != (4,) or not np.all(np.isfinite(intr)) or intr[0] <= 0 or intr[1] <= 0:
        raise TofmapError(f"'intrinsics' must be [fx, fy, cx, cy] with fx, fy > 0, found {intr.tolist()}",
                          path=where, frame=frame)
    if np.issubdtype(depth.dtype, np.integer):
        if "depth_scale" not in keys:
            raise TofmapError("integer 'depth' needs 'depth_scale' (metres per unit)", path=where, frame=frame)
        z = depth.astype(np.float32) * _scale(arrays, "depth_scale", where, frame)
    else:
        z = depth.astype(np.float32)
    rays = _rays(depth.shape, tuple(intr))
    return clean_xyz(rays * z[..., None])


_RAY_CACHE: dict = {}


def _rays(shape: tuple[int, int], intr: tuple[float, ...]) -> np.ndarray:
    key = (shape, intr)
    if key not in _RAY_CACHE:
        _RAY_CACHE.clear()
        _RAY_CACHE[key] = pixel_rays(shape, dict(zip(("fx", "fy", "cx", "cy"), intr)))
    return _RAY_CACHE[key]


class NpzFrames(FrameSource):
    """Frames listed in ``frames.txt`` as ``t file.npz``, one ``.npz`` a frame."""

    format_name = "npz"

    def __init__(self, folder: str | Path):
        self.path = Path(folder)
        self.timestamps, self.names = read_frame_index(self.path / INDEX_NAME)

    def describe(self, i: int) -> str:
        return str(self.path / self.names[i])

    def _read(self, i: int) -> Frame:
        where = self.describe(i)
        arrays = load_npz(where, i)
        check_frame_arrays(arrays, where, i)
        xyz = xyz_from_arrays(arrays, where, i)
        conf = _image(arrays, "confidence", xyz.shape[:2], where, i)
        amp = _image(arrays, "amplitude", xyz.shape[:2], where, i)
        return Frame(i, float(self.timestamps[i]), xyz, normalise_confidence(conf),
                     None if amp is None else amp.astype(np.float32))


def write_npz_frame(path: str | Path, xyz: np.ndarray, confidence: np.ndarray | None = None,
                    amplitude: np.ndarray | None = None, millimetres: bool = True,
                    intrinsics: tuple[float, float, float, float] | None = None) -> None:
    """Write one frame atomically. ``xyz`` (H, W, 3) metres, NaN where invalid; stored
    as int16 mm (``millimetres``, range ±32 m) or float32 — or, given the pinhole
    ``intrinsics`` (fx, fy, cx, cy) the points lie on, as uint16 mm depth (Z, up to
    65 m). ``confidence`` in [0, 1] is stored as uint8 0–255; ``amplitude`` as uint16."""
    xyz = np.asarray(xyz, dtype=np.float32)
    invalid = ~np.isfinite(xyz).all(axis=-1)
    arrays: dict[str, np.ndarray] = {}
    if intrinsics is not None:
        z = np.where(invalid, 0, np.round(xyz[..., 2] * 1000.0)).clip(0, 65535)
        arrays["depth"] = z.astype(np.uint16)
        arrays["depth_scale"] = np.float32(0.001)
        arrays["intrinsics"] = np.asarray(intrinsics, dtype=np.float64)
    elif millimetres:
        q = np.where(invalid[..., None], 0, np.round(xyz * 1000.0)).clip(-32767, 32767).astype(np.int16)
        arrays["xyz"] = q
        arrays["xyz_scale"] = np.float32(0.001)
    else:
        arrays["xyz"] = np.where(invalid[..., None], 0, xyz).astype(np.float32)
    if confidence is not None:
        arrays["confidence"] = np.round(np.clip(confidence, 0, 1) * 255).astype(np.uint8)
    if amplitude is not None:
        arrays["amplitude"] = np.clip(np.nan_to_num(amplitude), 0, 65535).astype(np.uint16)
    with atomic_path(Path(path)) as tmp:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)


def write_frame_index(folder: str | Path, times: np.ndarray, names: list[str]) -> None:
    lines = ["# t[s] file  (camera clock)"] + [f"{t:.6f} {n}" for t, n in zip(times, names)]
    atomic_write_text(Path(folder) / INDEX_NAME, "\n".join(lines) + "\n")
