"""Strict PNG decoding for depth images: the chunk structure is checked first (every
chunk whole with a matching CRC-32, up to the IEND chunk), then Pillow decodes the
pixels, raising on a broken compressed stream. A truncated or corrupted file is an
error naming it, never an image read in part."""
from __future__ import annotations

import io
import struct
import zlib
from pathlib import Path

import numpy as np
from PIL import Image

from tofmap.errors import TofmapError
from tofmap.text import read_bytes

SIGNATURE = b"\x89PNG\r\n\x1a\n"


def check_png_chunks(data: bytes, path: str | Path, frame: int | None = None) -> None:
    """Refuse PNG bytes without the signature, with a chunk cut short or failing its
    CRC-32, or ending before the IEND chunk."""
    if not data.startswith(SIGNATURE):
        raise TofmapError("not a PNG file (no PNG signature)", path=path, frame=frame)
    view, pos = memoryview(data), len(SIGNATURE)
    while True:
        if pos + 12 > len(data):
            raise TofmapError(f"truncated PNG: ends at byte {len(data)} before its IEND chunk", path=path,
                              frame=frame)
        length, kind = struct.unpack_from(">I4s", data, pos)
        end = pos + 12 + length
        name = kind.decode("latin-1")
        if end > len(data):
            raise TofmapError(f"truncated PNG: chunk '{name}' at byte {pos} needs {end - len(data)} more bytes",
                              path=path, frame=frame)
        if zlib.crc32(view[pos + 4:end - 4]) != struct.unpack_from(">I", data, end - 4)[0]:
            raise TofmapError(f"corrupted PNG: chunk '{name}' at byte {pos} fails its CRC", path=path, frame=frame)
        if kind == b"IEND":
            return
        pos = end


def read_png(path: str | Path, frame: int | None = None) -> np.ndarray:
    """The pixels of a PNG file, decoded strictly: (H, W) for gray images, uint16 for
    16-bit ones."""
    data = read_bytes(path, frame)
    check_png_chunks(data, path, frame)
    try:
        with Image.open(io.BytesIO(data), formats=["PNG"]) as image:
            image.load()
            return np.asarray(image)
    except (OSError, ValueError, SyntaxError, zlib.error, Image.DecompressionBombError) as exc:
        raise TofmapError(f"unreadable PNG ({exc})", path=path, frame=frame) from None
