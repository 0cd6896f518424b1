"""User-facing errors: each names the file, and where it can the line, field or frame."""
from __future__ import annotations

from pathlib import Path


class TofmapError(Exception):
    """An error caused by the user's input; the CLI prints it without a traceback."""

    def __init__(self, message: str, path: str | Path | None = None, line: int | None = None,
                 field: str | None = None, frame: int | None = None):
        self.path = None if path is None else str(path)
        self.line = line
        self.field = field
        self.frame = frame
        self.message = message
        super().__init__(self.__str__())

    def __str__(self) -> str:
        where = []
        if self.path is not None:
            where.append(self.path)
        if self.line is not None:
            where.append(f"line {self.line}")
        if self.frame is not None:
            where.append(f"frame {self.frame}")
        if self.field is not None:
            where.append(f"field '{self.field}'")
        prefix = ", ".join(where)
        return f"{prefix}: {self.message}" if prefix else self.message
