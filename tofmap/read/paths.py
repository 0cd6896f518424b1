"""File names written in inputs (recording.toml, frames.txt, depth.txt) must name files
inside the folder of the file that lists them: tofmap reads nothing else."""
from __future__ import annotations

from pathlib import Path

from tofmap.errors import TofmapError


def inside(folder: Path, name: str, listed_in: Path, line: int | None = None) -> Path:
    """``folder / name``, refused when ``name`` is absolute, climbs out with ``..`` or
    resolves (through symlinks) outside ``folder``."""
    target = folder / name
    base = folder.resolve()
    if Path(name).is_absolute() or not target.resolve().is_relative_to(base):
        raise TofmapError(f"'{name}' leaves the folder {base} of {listed_in.name}; tofmap only reads files "
                          "inside it", path=listed_in, line=line)
    return target
