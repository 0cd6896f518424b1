"""Layouts by registry: each layout a reader opens, and the ordered clues that tell a
path's layout. The recording readers (tofmap.read.layouts) and the scan-log readers
(tofmap.scan2d.read) each keep one table."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

from tofmap.errors import TofmapError


@dataclass(frozen=True)
class Layout:
    """A layout: its ``name`` (``--format``), a one-line ``description`` for help and
    errors, ``open`` (the reader; imports it needs only when called) and the
    layout-specific options it ``accepts``."""

    name: str
    description: str
    open: Callable[..., Any]
    accepts: frozenset[str] = frozenset()


@dataclass(frozen=True)
class Clue:
    """One step of detection: when ``detects(path, options)`` holds, ``path`` has the
    layout named ``layout``. A clue without a layout refuses the path: its ``detects``
    raises TofmapError saying why when it applies, and is false otherwise."""

    detects: Callable[[Path, Any], bool]
    layout: str | None = None


class Registry:
    """Layouts in the order they are listed (``names``), and clues tried in their order;
    ``unknown`` is the error for a path no clue detects. ``kind`` names the layouts in
    errors ('format', 'scan format')."""

    def __init__(self, kind: str, layouts: Sequence[Layout], clues: Sequence[Clue], unknown: str = ""):
        self.kind = kind
        self.layouts = {layout.name: layout for layout in layouts}
        self.clues = tuple(clues)
        self.unknown = unknown
        missing = {c.layout for c in self.clues if c.layout is not None} - set(self.layouts)
        if missing:
            raise ValueError(f"clues name unregistered layouts: {', '.join(sorted(missing))}")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self.layouts)

    def layout(self, name: str) -> Layout:
        """The layout called ``name``; an unknown name is refused listing the known ones."""
        if name not in self.layouts:
            raise TofmapError(f"unknown {self.kind} '{name}'; known: {', '.join(self.names)}")
        return self.layouts[name]

    def detect(self, path: Path, options: Any = None) -> Layout:
        """The layout of the first clue that detects ``path``."""
        for clue in self.clues:
            if clue.detects(path, options) and clue.layout is not None:
                return self.layouts[clue.layout]
        raise TofmapError(self.unknown, path=path)

    def accepting(self, option: str) -> Layout:
        """The first layout that accepts the layout-specific ``option``."""
        return next(layout for layout in self.layouts.values() if option in layout.accepts)
