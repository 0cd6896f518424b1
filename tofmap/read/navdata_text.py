"""Colon-delimited navdata text: a ``name[unit]`` header line, then one sample a line.

The first field is the NTP-synchronised timestamp. Values are converted to SI on
reading (see ``tofmap.units``); unknown columns are kept. Malformed lines are errors
naming the line and field, or, with ``lenient=True``, skipped and counted. A clock
that goes back is an error in either mode. The file is UTF-8 (a byte-order mark is dropped).
"""
from __future__ import annotations

import io
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from tofmap.atomic import atomic_path
from tofmap.errors import TofmapError
from tofmap.read.report import ReadReport
from tofmap.text import read_bytes, text_bytes
from tofmap.units import TEXT_UNIT, known_units, si_scale

STREAM = "navdata"
_HEADER_FIELD = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_.\-]*)\s*(?:\[([^\[\]]*)\])?\s*$")
_NUMBER = re.compile(
    r"^\s*[+-]?(?:(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?|nan|inf|infinity)\s*$", re.IGNORECASE)
_NA_VALUES = ["nan", "NaN", "NAN", "-nan", "+nan", "-NaN"]
TIME_ALIASES = ("t", "time", "timestamp", "stamp")

#: a gap is a step between samples longer than this many median sample periods
GAP_FACTOR = 5.0


@dataclass
class Column:
    name: str
    unit: str          # as written in the file ('' when none)
    si_unit: str       # internal unit, or 'text'
    scale: float


@dataclass
class NavData:
    """Navigation samples in SI units: ``table`` has column ``t`` (s, navdata clock)
    first, then one column per field (see docs/recording.md for the standard names)."""

    table: pd.DataFrame
    units: dict[str, str]            # column -> SI unit ('text' for text columns)
    file_units: dict[str, str]       # column -> unit as written in the file
    path: Path | None = None
    report: ReadReport = field(default_factory=ReadReport)
    lines: np.ndarray | None = None  # (N,) file line number of each row, 1-based
    axes: str = "body"               # frame of the vector columns: "body", or "camera" (TUM accelerometer)
    profile: str = "tofmap"          # the column profile the file was read with (tofmap.read.navdata_profile)
    #: column -> how it was converted from a raw field (a navdata_profile.FieldMap: offset, scale, sign)
    conversions: dict = field(default_factory=dict)

    @property
    def t(self) -> np.ndarray:
        return self.table["t"].to_numpy()

    def rate_hz(self) -> float:
        dt = np.diff(self.t)
        dt = dt[dt > 0]
        return float(1.0 / np.median(dt)) if len(dt) else float("nan")

    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0]) if len(self.table) > 1 else 0.0


def parse_header(line: str, path: Path) -> list[Column]:
    """Parse ``name[unit]:name[unit]:…``; the first field must be a time."""
    columns: list[Column] = []
    seen: set[str] = set()
    for k, raw in enumerate(line.rstrip("\r\n").split(":")):
        m = _HEADER_FIELD.match(raw)
        if not m:
            raise TofmapError(f"header field {k + 1} '{raw.strip()}' is not of the form name[unit]",
                              path=path, line=1)
        name, unit = m.group(1), (m.group(2) or "").strip()
        if k == 0:
            name = "t" if name.lower() in TIME_ALIASES else name
        if name in seen:
            raise TofmapError(f"column '{name}' appears twice in the header", path=path, line=1)
        seen.add(name)
        if unit.lower() == TEXT_UNIT:
            columns.append(Column(name, unit, TEXT_UNIT, 1.0))
            continue
        try:
            si_unit, scale = si_scale(unit)
        except KeyError:
            raise TofmapError(f"unknown unit '{unit}'; known units: {', '.join(known_units())}",
                              path=path, line=1, field=name) from None
        columns.append(Column(name, unit, si_unit, scale))
    if columns[0].si_unit != "s":
        raise TofmapError(f"the first field must be the timestamp in a time unit (s, ms, us, ns), "
                          f"found '{columns[0].name}[{columns[0].unit}]'", path=path, line=1)
    if len(columns) < 2:
        raise TofmapError("the header names only a timestamp: no data columns", path=path, line=1)
    return columns


def _line_problem(parts: list[bytes], columns: list[Column]) -> tuple[str | None, str]:
    """Why a split data line is malformed: (field name or None, message); ('', '') if fine."""
    if len(parts) != len(columns):
        return None, f"expected {len(columns)} fields, found {len(parts)}"
    for part, col in zip(parts, columns):
        if col.si_unit == TEXT_UNIT:
            continue
        text = part.decode("utf-8", "replace")
        if not _NUMBER.match(text):
            return col.name, f"'{text.strip()[:40]}' is not a number"
    return "", ""


def read_navdata_text(path: str | Path, lenient: bool = False) -> NavData:
    """Read a colon-delimited navdata file into SI units.

    Strict (default): the first malformed line raises TofmapError with line and field.
    ``lenient``: malformed lines are skipped and counted in ``report``.
    A timestamp smaller than the previous one raises TofmapError in either mode
    (``check_time``). Non-finite values, duplicate timestamps and gaps are reported
    (count and line numbers) in either mode; non-finite values are kept as NaN.
    """
    path = Path(path)
    lines = text_bytes(read_bytes(path), path).split(b"\n")
    header_idx = header_line(lines, path)
    columns = parse_header(lines[header_idx].decode("utf-8"), path)
    report = ReadReport()
    table, line_numbers = parse_body(lines, header_idx, columns, path, lenient, report)
    for col in columns:
        if col.si_unit != TEXT_UNIT and col.scale != 1.0:
            table[col.name] = table[col.name] * col.scale
    table, line_numbers = check_time(table, line_numbers, path, lenient, report)
    if len(table) == 0:
        raise TofmapError("no valid navdata samples", path=path)
    check_values(table, columns, line_numbers, report)
    return NavData(table=table,
                   units={c.name: c.si_unit for c in columns},
                   file_units={c.name: c.unit for c in columns},
                   path=path, report=report, lines=line_numbers)


def header_line(lines: list[bytes], path: Path) -> int:
    """Index of the header: the first line that is neither blank nor a ``#`` comment."""
    idx = next((i for i, ln in enumerate(lines) if ln.strip() and not ln.lstrip().startswith(b"#")), None)
    if idx is None:
        raise TofmapError("empty navdata file: no header line", path=path)
    return idx


def parse_body(lines: list[bytes], header_idx: int, columns: list[Column], path: Path, lenient: bool,
               report: ReadReport, delimiter: str = ":") -> tuple[pd.DataFrame, np.ndarray]:
    """The data lines after the header as a table of ``columns`` (file units; text
    columns as strings) and their 1-based line numbers. ``#`` and blank lines are
    ignored; a line with the wrong number of fields or a field that is not a number
    raises TofmapError naming line and field, or with ``lenient`` is skipped and counted."""
    sep = delimiter.encode()
    ncol = len(columns)
    # Pre-scan: which lines are data and have the right number of fields (cheap, exact).
    data_lines: list[int] = []
    bad_lines: list[int] = []
    for i in range(header_idx + 1, len(lines)):
        ln = lines[i]
        s = ln.strip()
        if not s or s.startswith(b"#"):
            continue
        if ln.count(sep) != ncol - 1:
            bad_lines.append(i)
        else:
            data_lines.append(i)

    def problem(i: int) -> tuple[str | None, str]:
        return _line_problem(lines[i].rstrip(b"\r").split(sep), columns)

    def fail_at_first_problem() -> None:
        """Strict mode: raise for the first malformed line in file order."""
        for i in sorted(data_lines + bad_lines):
            fieldname, msg = problem(i)
            if msg:
                raise TofmapError(msg, path=path, line=i + 1, field=fieldname or None)
        raise TofmapError("navdata could not be parsed; please report this file", path=path)

    if bad_lines and not lenient:
        fail_at_first_problem()
    table = _parse_rows(lines, data_lines, columns, delimiter)
    if table is None:  # some field did not parse: find the lines exactly
        if not lenient:
            fail_at_first_problem()
        bad_fields = [i for i in data_lines if problem(i)[1]]
        bad_lines = sorted(bad_lines + bad_fields)
        bad_set = set(bad_fields)
        data_lines = [i for i in data_lines if i not in bad_set]
        table = _parse_rows(lines, data_lines, columns, delimiter)
        if table is None:  # pragma: no cover - the two parsers disagree
            raise TofmapError("navdata could not be parsed; please report this file", path=path)
    for i in bad_lines:
        report.add(STREAM, "malformed lines skipped", i + 1)
    return table, np.asarray(data_lines, dtype=np.int64) + 1


def _parse_rows(lines: list[bytes], idx: list[int], columns: list[Column],
                delimiter: str = ":") -> pd.DataFrame | None:
    """Parse the given lines with pandas' C parser; None when a field is not a number."""
    names = [c.name for c in columns]
    if not idx:
        return pd.DataFrame({n: pd.Series(dtype=float) for n in names})
    if idx == list(range(idx[0], idx[0] + len(idx))):
        body = b"\n".join(lines[idx[0]: idx[-1] + 1])
    else:
        body = b"\n".join(lines[i] for i in idx)
    dtypes = {c.name: (str if c.si_unit == TEXT_UNIT else np.float64) for c in columns}
    try:
        return pd.read_csv(io.BytesIO(body), sep=delimiter, header=None, names=names, dtype=dtypes,
                           keep_default_na=False, na_values={c.name: _NA_VALUES for c in columns
                                                             if c.si_unit != TEXT_UNIT},
                           skip_blank_lines=False, comment=None, engine="c")
    except (ValueError, pd.errors.ParserError):
        return None


def check_time(table: pd.DataFrame, line_numbers: np.ndarray, path: Path, lenient: bool,
                report: ReadReport) -> tuple[pd.DataFrame, np.ndarray]:
    """Drop (lenient) or reject rows without a finite time; reject a clock that goes
    back (a time below the previous sample's, in either mode: a reset or a glitch of
    the clock, which no later stage can undo); report duplicates and gaps."""
    t = table["t"].to_numpy()
    bad = ~np.isfinite(t)
    if bad.any():
        first = int(np.argmax(bad))
        if not lenient:
            raise TofmapError("timestamp is not finite", path=path, line=int(line_numbers[first]), field="t")
        for k in np.flatnonzero(bad):
            report.add(STREAM, "lines with a non-finite timestamp skipped", int(line_numbers[k]))
        table = table[~bad].reset_index(drop=True)
        t = table["t"].to_numpy()
        line_numbers = line_numbers[~bad]
    back = np.flatnonzero(np.diff(t) < 0)
    if len(back):
        k = int(back[0]) + 1
        raise TofmapError(f"the clock goes back by {t[k - 1] - t[k]:.6g} s, to {t[k]:.6f} s from "
                          f"{t[k - 1]:.6f} s on line {int(line_numbers[k - 1])}; time must not decrease",
                          path=path, line=int(line_numbers[k]), field="t")
    report_time_order(t, [int(n) for n in line_numbers], report)
    return table, line_numbers


def report_time_order(t: np.ndarray, positions: list, report: ReadReport, stream: str = STREAM) -> None:
    """Report timestamps going backwards, duplicates and gaps (a step longer than
    GAP_FACTOR median periods) at ``positions[k]`` (line numbers, or labels) of sample k."""
    dt = np.diff(t)
    for k in np.flatnonzero(dt < 0):
        report.add(stream, "timestamps going backwards", positions[k + 1])
    for k in np.flatnonzero(dt == 0):
        report.add(stream, "duplicate timestamps", positions[k + 1])
    pos = dt[dt > 0]
    if len(pos):
        period = float(np.median(pos))
        gaps = np.flatnonzero(dt > GAP_FACTOR * period)
        if len(gaps):
            f = report.finding(stream, "gaps", detail=f"longest {dt[gaps].max():.3f} s; a gap is > "
                               f"{GAP_FACTOR:g}× the median period {period * 1e3:.2f} ms")
            for k in gaps:
                f.add(positions[k + 1])


def check_values(table: pd.DataFrame, columns: list[Column], line_numbers: np.ndarray,
                  report: ReadReport) -> None:
    for col in columns[1:]:
        if col.si_unit == TEXT_UNIT:
            continue
        v = table[col.name].to_numpy()
        bad = ~np.isfinite(v)
        if bad.any():
            f = report.finding(STREAM, f"non-finite values in '{col.name}' (kept as NaN)")
            idx = np.flatnonzero(bad)
            f.count += len(idx)
            f.positions.extend(int(line_numbers[k]) for k in idx[:20])
            if np.isinf(v).any():
                table.loc[np.isinf(v), col.name] = np.nan


def format_header(names: list[str], units: dict[str, str]) -> str:
    return ":".join(f"{n}[{units[n]}]" if units.get(n) else n for n in names)


def write_navdata_text(path: str | Path, table: pd.DataFrame, file_units: dict[str, str],
                       float_format: str = "%.7g") -> None:
    """Write an SI table as colon-delimited navdata, converting each column to
    ``file_units[col]`` (a unit spelling of tofmap.units; '' for dimensionless) and
    writing it with ``float_format`` ("%.17g": every float64 exactly), NaN as ``nan``.
    The ``t`` column is written first, with microsecond precision. Atomic."""
    names = ["t"] + [c for c in table.columns if c != "t"]
    units = {n: file_units.get(n, "") for n in names}
    units["t"] = units.get("t") or "s"
    out = {}
    for n in names:
        unit = units[n]
        if unit.lower() == TEXT_UNIT:
            out[n] = table[n].astype(str)
            continue
        _, scale = si_scale(unit)
        values = table[n].to_numpy(dtype=float) / scale
        out[n] = np.char.mod("%.6f", values) if n == "t" else values
    header = format_header(["time" if n == "t" else n for n in names], {("time" if n == "t" else n): u
                                                                       for n, u in units.items()})
    body = pd.DataFrame(out)
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="\n") as fh:
            fh.write(header + "\n")
            body.to_csv(fh, sep=":", header=False, index=False, lineterminator="\n", float_format=float_format,
                        na_rep="nan")
