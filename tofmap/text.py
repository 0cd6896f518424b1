"""Reading input files: only regular files, and text strictly as UTF-8 (a leading
byte-order mark is accepted and dropped). Every failure is one TofmapError naming the file."""
from __future__ import annotations

import codecs
import os
import stat
import tomllib
from pathlib import Path

from tofmap.errors import TofmapError

_KINDS = ((stat.S_ISDIR, "a folder"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"))


def check_regular_file(path: str | Path, frame: int | None = None) -> None:
    """Refuse a path that is missing or not a regular file, without opening it (a FIFO
    or a device would block or never end)."""
    try:
        mode = os.stat(path).st_mode
    except FileNotFoundError:
        raise TofmapError("file not found", path=path, frame=frame) from None
    except OSError as exc:
        raise TofmapError(f"cannot read: {exc.strerror}", path=path, frame=frame) from None
    if not stat.S_ISREG(mode):
        kind = next((name for test, name in _KINDS if test(mode)), "not a regular file")
        raise TofmapError(f"is {kind}, not a regular file; tofmap reads only regular files", path=path,
                          frame=frame)


def read_bytes(path: str | Path, frame: int | None = None) -> bytes:
    """The bytes of a regular file (``frame``: the frame it holds, for messages)."""
    check_regular_file(path, frame)
    try:
        return Path(path).read_bytes()
    except OSError as exc:
        raise TofmapError(f"cannot read: {exc.strerror}", path=path, frame=frame) from None


def decode_text(data: bytes, path: str | Path) -> str:
    """``data`` as UTF-8 text without its byte-order mark; not UTF-8, or holding a NUL
    byte (binary), is an error giving the offset of the first bad byte."""
    start = len(codecs.BOM_UTF8) if data.startswith(codecs.BOM_UTF8) else 0
    try:
        text = data[start:].decode("utf-8")
    except UnicodeDecodeError as exc:
        _refuse(data, path, start + exc.start)
    if "\0" in text:
        _refuse(data, path, data.index(b"\0"))
    return text


def _refuse(data: bytes, path: str | Path, offset: int) -> None:
    nul = data.find(b"\0")
    offset = min(offset, nul) if nul >= 0 else offset
    raise TofmapError(f"not a text file (binary or not UTF-8, first bad byte at offset {offset})", path=path)


def text_bytes(data: bytes, path: str | Path) -> bytes:
    """``data`` checked as by ``decode_text``, as bytes without the byte-order mark."""
    decode_text(data, path)
    return data[len(codecs.BOM_UTF8):] if data.startswith(codecs.BOM_UTF8) else data


def read_text(path: str | Path) -> str:
    """A text input file as a string: a regular file, UTF-8, byte-order mark dropped."""
    return decode_text(read_bytes(path), path)


def read_toml(path: str | Path) -> dict:
    """A TOML input file, parsed (read as by ``read_text``)."""
    try:
        return tomllib.loads(read_text(path))
    except tomllib.TOMLDecodeError as exc:
        raise TofmapError(f"not valid TOML: {exc}", path=path) from None
