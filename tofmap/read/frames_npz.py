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

from pathlib import Path

import numpy as np

from tofmap.atomic import atomic_path, atomic_write_text
from tofmap.errors import TofmapError
from tofmap.read.frames import Frame, FrameSource, clean_xyz, normalise_confidence
from tofmap.read.pinhole import pixel_rays

INDEX_NAME = "frames.txt"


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
    """Read a ``t name`` list ('#' comments), as TUM's depth.txt and tofmap's frames.txt."""
    times, names = [], []
    try:
        text = index.read_text()
    except OSError as exc:
        raise TofmapError(f"cannot read frame list: {exc.strerror}", path=index) from exc
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.split()
        if len(parts) != 2:
            raise TofmapError(f"expected 't file', found {len(parts)} fields", path=index, line=lineno)
        times.append(parse_timestamp(parts[0], index, lineno))
        names.append(parts[1])
    t = np.asarray(times, dtype=np.float64)
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        k = int(np.argmax(np.diff(t) <= 0)) + 1
        raise TofmapError(f"frame timestamps are not increasing at frame {k}", path=index, frame=k)
    return t, names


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
        xyz = xyz.astype(np.float32) * np.float32(arrays["xyz_scale"])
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
        z = depth.astype(np.float32) * np.float32(arrays["depth_scale"])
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
        try:
            with np.load(where, allow_pickle=False) as z:
                xyz = xyz_from_arrays(z, where, i)
                conf = normalise_confidence(z["confidence"]) if "confidence" in z else None
                amp = z["amplitude"].astype(np.float32) if "amplitude" in z else None
        except (OSError, ValueError) as exc:
            raise TofmapError(f"unreadable frame file: {exc}", path=where, frame=i) from exc
        return Frame(i, float(self.timestamps[i]), xyz, conf, amp)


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
