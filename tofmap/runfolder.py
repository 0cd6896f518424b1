"""Output folders a user can trust with the only copy of a flight.

- ``refuse_inputs``: an output path (symlinks resolved) that is an input file, lies
  inside a recording being read, or holds one, is refused before any work.
- ``run_folder``: a run is written into a temporary sibling folder that is renamed into
  place when complete, so the folder holds one whole run or nothing. An existing run
  folder is replaced whole only with ``overwrite``; a folder tofmap did not write is
  never replaced. A lock file beside the folder stops a second run into it, and the
  temporary folders of killed runs are removed by the next run (once their process is
  gone).
- ``folder_lock``: the same lock, for commands that add files to a finished run
  (``tofmap evaluate``, ``tofmap report``).
- ``content_hash``: what derived files (evaluation.json, report.html) record of the
  trajectory and configuration they were computed from.
"""
from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Iterable, Iterator

from tofmap.atomic import write_error
from tofmap.errors import TofmapError

#: the marker every run folder holds: the command that wrote it, as JSON
MARKER = ".tofmap-run"
#: files that mark a folder without a marker as a tofmap run
RUN_FILES = ("summary.json", "nav_summary.json")
#: files that mark a folder as a recording: replaced only by a simulation over one it wrote
RECORDING_FILES = ("recording.toml", "navdata.txt", "frames", "depth.txt")
TEMP_TAG = ".tofmap-tmp-"
OLD_TAG = ".tofmap-old-"


def resolved(path: str | Path) -> Path:
    """``path`` absolute with every symlink resolved (the path need not exist)."""
    return Path(os.path.realpath(Path(path).expanduser()))


def _inside(path: Path, folder: Path) -> bool:
    return path == folder or folder in path.parents


def refuse_inputs(output: str | Path, inputs: Iterable[str | Path | None], *, replaces_folder: bool = False) -> None:
    """TofmapError when ``output`` is one of ``inputs`` or lies inside an input folder
    (a recording); with ``replaces_folder`` (the output is a folder written whole) also
    when it holds an input. ``None`` inputs are ignored."""
    out = resolved(output)
    for given in inputs:
        if given is None:
            continue
        inp = resolved(given)
        if out == inp:
            raise TofmapError(f"the output is an input ({given}); tofmap never writes over its inputs: "
                              "choose another output", path=output)
        if inp.is_dir() and _inside(out, inp):
            raise TofmapError(f"the output lies inside the input {given}; tofmap never writes into a recording: "
                              "choose an output outside it", path=output)
        if replaces_folder and _inside(inp, out):
            raise TofmapError(f"the output folder holds the input {given}; a run folder is replaced whole, so it "
                              "cannot be a folder of inputs: choose another output", path=output)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_stale_temporaries(out: Path) -> list[Path]:
    """Remove the temporary folders that killed runs into ``out`` left beside it (those
    whose process is gone); return them."""
    removed = []
    prefixes = tuple(f".{out.name}{tag}" for tag in (TEMP_TAG, OLD_TAG))
    for tmp in (out.parent.iterdir() if out.parent.is_dir() else ()):
        if tmp.name.startswith(prefixes):
            try:
                pid = int(tmp.name.rsplit("-", 2)[-2])
            except (ValueError, IndexError):
                continue
            if not _pid_alive(pid):
                shutil.rmtree(tmp, ignore_errors=True)
                removed.append(tmp)
    return removed


@contextlib.contextmanager
def folder_lock(out: str | Path) -> Iterator[None]:
    """Hold ``.NAME.tofmap.lock`` beside the folder ``out`` (an advisory ``flock``,
    released when the process ends, even by SIGKILL); TofmapError when another process
    holds it."""
    shown, out = Path(out), resolved(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    lock_path = out.parent / f".{out.name}.tofmap.lock"
    while True:
        try:
            fd = os.open(lock_path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as exc:
            raise write_error(shown, exc) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "?"
            os.close(fd)
            raise TofmapError(f"another tofmap process (pid {holder}) is writing this folder; wait for it to "
                              f"end, or choose another output (lock: {lock_path})", path=shown) from None
        # the holder before us may have removed the file after we opened it: lock the file that is there
        try:
            same = os.fstat(fd).st_ino == os.stat(lock_path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    except OSError as exc:
        os.unlink(lock_path)
        os.close(fd)
        raise write_error(shown, exc) from None
    try:
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(lock_path)
        os.close(fd)


def marker_command(path: Path) -> str | None:
    """The command recorded in the folder's marker (``run_folder``), or None."""
    try:
        return str(json.loads((path / MARKER).read_text(encoding="utf-8"))["command"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def is_run_folder(path: Path) -> bool:
    """Whether ``path`` is a folder tofmap wrote (its marker, or the files of a run)."""
    return path.is_dir() and (marker_command(path) is not None or any((path / n).exists() for n in RUN_FILES))


def holds_recording(path: Path) -> bool:
    """Whether the folder ``path`` holds a recording (its files, docs/recording.md)."""
    return any((path / name).exists() for name in RECORDING_FILES)


def _check_replaceable(out: Path, overwrite: bool, shown: Path, command: str) -> None:
    """TofmapError (naming ``shown``) unless ``out`` may become the new run folder of
    ``command``."""
    if not out.exists() and not out.is_symlink():
        return
    if not out.is_dir():
        raise TofmapError("the output exists and is not a folder: choose another output", path=shown)
    if not any(out.iterdir()):
        return
    if not overwrite:
        raise TofmapError("the output folder exists; a run folder is written whole: give --overwrite to replace "
                          "it, or choose another output", path=shown)
    made_by = marker_command(out) or ""
    if holds_recording(out) and not (command.startswith("tofmap simulate") and made_by.startswith("tofmap simulate")):
        raise TofmapError("the output folder holds a recording; tofmap never replaces a recording (only "
                          "`tofmap simulate --overwrite` one it simulated): choose another output", path=shown)
    if not is_run_folder(out):
        raise TofmapError(f"the output folder is not a tofmap run (no {MARKER} or summary file), so it is not "
                          "replaced even with --overwrite: choose another output", path=shown)


@contextlib.contextmanager
def run_folder(out: str | Path, *, inputs: Iterable[str | Path | None] = (), overwrite: bool = False,
               command: str = "") -> Iterator[Path]:
    """Yield a new temporary folder beside ``out`` to write a whole run into; when the
    block ends without an error it becomes ``out`` (an existing run folder there is
    replaced whole, which needs ``overwrite``), else it is removed. ``inputs``: paths the
    run reads (``refuse_inputs``); ``command``: recorded in the folder's marker."""
    given = Path(out)
    out = resolved(given)
    inputs = list(inputs)
    refuse_inputs(given, inputs, replaces_folder=True)
    with folder_lock(out):
        remove_stale_temporaries(out)
        _check_replaceable(out, overwrite, given, command)
        tmp = out.parent / f".{out.name}{TEMP_TAG}{os.getpid()}-{os.urandom(3).hex()}"
        try:
            tmp.mkdir(mode=0o777)
        except OSError as exc:
            raise write_error(given, exc) from None
        try:
            yield tmp
            (tmp / MARKER).write_text(json.dumps({"command": command}) + "\n")
            _replace(tmp, out)
        except BaseException as exc:
            shutil.rmtree(tmp, ignore_errors=True)
            _name_final(exc, tmp, given)
            raise


def _name_final(exc: BaseException, tmp: Path, out: Path) -> None:
    """An error about a file in the temporary folder names it as it would be in ``out``."""
    attr = "path" if isinstance(exc, TofmapError) else "filename" if isinstance(exc, OSError) else None
    where = getattr(exc, attr, None) if attr else None
    if isinstance(where, str) and _inside(Path(where), tmp):
        setattr(exc, attr, str(out / Path(where).relative_to(tmp)))


def _replace(tmp: Path, out: Path) -> None:
    """Rename the finished ``tmp`` to ``out``; an existing ``out`` is moved aside first
    and removed after (a kill in between leaves no ``out``, never a mixed one)."""
    old = None
    if out.is_dir() and any(out.iterdir()):
        old = out.parent / f".{out.name}{OLD_TAG}{os.getpid()}-{os.urandom(3).hex()}"
        os.rename(out, old)
    elif out.is_dir():
        out.rmdir()
    try:
        os.rename(tmp, out)
    except OSError as exc:
        if old is not None:
            os.rename(old, out)
        raise TofmapError(f"could not move the finished run into place: {exc.strerror}", path=out) from None
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def refuse_existing_file(path: str | Path, overwrite: bool, what: str = "file") -> None:
    """TofmapError when the output file ``path`` exists and ``overwrite`` is not given."""
    path = Path(path)
    if path.is_dir():
        raise TofmapError(f"the output {what} is a folder: give a file name", path=path)
    if path.exists() and not overwrite:
        raise TofmapError(f"the output {what} exists: give --overwrite to replace it, or choose another name",
                          path=path)


def content_hash(*parts: bytes | str | dict | Path) -> str:
    """SHA-256 (hex) of files' bytes (a Path), strings and JSON-able dicts (canonical
    JSON), in order."""
    h = hashlib.sha256()
    for part in parts:
        if isinstance(part, Path):
            data = part.read_bytes()
        elif isinstance(part, dict):
            data = json.dumps(part, sort_keys=True, default=str).encode()
        elif isinstance(part, str):
            data = part.encode()
        else:
            data = part
        h.update(len(data).to_bytes(8, "little"))
        h.update(data)
    return h.hexdigest()


def run_fingerprint(folder: str | Path, trajectory: str = "trajectory.tum") -> str:
    """The content hash of a run folder's ``trajectory`` file and of the configuration in
    its summary.json (``config`` and ``map_config``; none where there is no summary):
    what files derived from the run (evaluation.json, report.html) record, so that a file
    computed from another run is recognised."""
    folder = Path(folder)
    config: dict = {}
    try:
        summary = json.loads((folder / "summary.json").read_text(encoding="utf-8"))
        if isinstance(summary, dict):
            config = {k: summary.get(k) for k in ("config", "map_config")}
    except (OSError, ValueError):
        pass
    try:
        return content_hash(folder / trajectory, config)
    except OSError as exc:
        raise TofmapError(f"cannot read the run's trajectory: {exc.strerror}", path=folder / trajectory) from None
