"""The colon-delimited navdata reader: units, errors, findings, and corrupted input."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tofmap.errors import TofmapError
from tofmap.read.navdata_text import read_navdata_text, write_navdata_text
from tofmap.units import STANDARD_GRAVITY

HEADER = "time[s]:roll[deg]:ax[g]:vx[mm/s]:altitude[mm]:state"


def write(tmp_path: Path, text: str, name: str = "navdata.txt") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_units_are_converted_to_si(tmp_path):
    p = write(tmp_path, HEADER + "\n100.0:90:1:1000:1500:3\n100.005:-45:0.5:-250:10:2\n")
    nav = read_navdata_text(p)
    tab = nav.table
    assert list(tab.columns) == ["t", "roll", "ax", "vx", "altitude", "state"]
    assert tab["roll"].tolist() == pytest.approx([math.pi / 2, -math.pi / 4])
    assert tab["ax"].tolist() == pytest.approx([STANDARD_GRAVITY, STANDARD_GRAVITY / 2])
    assert tab["vx"].tolist() == pytest.approx([1.0, -0.25])
    assert tab["altitude"].tolist() == pytest.approx([1.5, 0.01])
    assert tab["state"].tolist() == [3, 2]
    assert nav.units["roll"] == "rad" and nav.file_units["roll"] == "deg"
    assert nav.lines.tolist() == [2, 3]
    assert not nav.report.lines()


def test_time_in_milliseconds_and_unknown_columns_kept(tmp_path):
    p = write(tmp_path, "stamp[ms]:battery[%]:custom\n1000:50:7\n1005:49:8\n")
    nav = read_navdata_text(p)
    assert nav.t.tolist() == pytest.approx([1.0, 1.005])
    assert nav.table["battery"].tolist() == pytest.approx([0.5, 0.49])
    assert nav.table["custom"].tolist() == [7, 8]


def test_text_columns(tmp_path):
    p = write(tmp_path, "time[s]:mode[text]:ax[g]\n1:hover:0\n2:land:0\n")
    assert read_navdata_text(p).table["mode"].tolist() == ["hover", "land"]


def test_unknown_unit_lists_known_ones(tmp_path):
    p = write(tmp_path, "time[s]:ax[furlongs]\n1:2\n")
    with pytest.raises(TofmapError) as e:
        read_navdata_text(p)
    msg = str(e.value)
    assert "unknown unit 'furlongs'" in msg and "deg/s" in msg and "mm/s" in msg and "line 1" in msg
    assert "ax" in msg


def test_first_field_must_be_time(tmp_path):
    with pytest.raises(TofmapError, match="first field must be the timestamp"):
        read_navdata_text(write(tmp_path, "roll[deg]:ax[g]\n1:2\n"))


def test_duplicate_column(tmp_path):
    with pytest.raises(TofmapError, match="appears twice"):
        read_navdata_text(write(tmp_path, "time[s]:ax[g]:ax[g]\n1:2:3\n"))


@pytest.mark.parametrize("bad_line, field, what", [
    ("100.01:abc:1:0:0:3", "roll", "not a number"),
    ("100.01:1:1:0:0", None, "expected 6 fields, found 5"),
    ("100.01:1:1:0:0:3:9", None, "expected 6 fields, found 7"),
    ("100.01::1:0:0:3", "roll", "not a number"),
])
def test_malformed_line_names_line_and_field(tmp_path, bad_line, field, what):
    text = HEADER + "\n100.0:1:1:0:0:3\n# a comment\n" + bad_line + "\n100.02:1:1:0:0:3\n"
    p = write(tmp_path, text)
    with pytest.raises(TofmapError) as e:
        read_navdata_text(p)
    err = e.value
    assert err.line == 4 and what in str(err) and str(p) in str(err)
    assert err.field == field


def test_lenient_skips_and_counts(tmp_path):
    text = HEADER + "\n100.0:1:1:0:0:3\n100.01:x:1:0:0:3\n100.02:1:1:0\n100.03:2:1:0:0:3\n"
    nav = read_navdata_text(write(tmp_path, text), lenient=True)
    assert nav.t.tolist() == pytest.approx([100.0, 100.03])
    f = nav.report.findings[("navdata", "malformed lines skipped")]
    assert f.count == 2 and f.positions == [3, 4]
    assert nav.lines.tolist() == [2, 5]


def test_nan_gaps_and_duplicates_are_reported(tmp_path):
    rows = [f"{100 + k * 0.005:.3f}:1:1:0:0:3" for k in range(20)]
    rows[3] = "100.015:nan:1:0:0:3"         # NaN value
    rows[5] = "100.025:1:inf:0:0:3"         # inf value
    rows[8] = rows[7]                        # duplicate timestamp
    rows[15:] = [f"{101 + k * 0.005:.3f}:1:1:0:0:3" for k in range(5)]  # a gap of ~0.9 s
    nav = read_navdata_text(write(tmp_path, HEADER + "\n" + "\n".join(rows) + "\n"))
    rep = nav.report
    assert rep.count("navdata", "non-finite values in 'roll' (kept as NaN)") == 1
    assert rep.findings[("navdata", "non-finite values in 'roll' (kept as NaN)")].positions == [5]
    assert rep.count("navdata", "non-finite values in 'ax' (kept as NaN)") == 1
    assert np.isnan(nav.table["ax"].iloc[5])  # inf is kept as NaN, not as inf
    assert rep.count("navdata", "duplicate timestamps") == 1
    assert rep.count("navdata", "gaps") == 1
    assert rep.findings[("navdata", "gaps")].positions == [17]
    assert len(nav.table) == 20  # nothing dropped


def test_nonfinite_time_is_an_error_or_skipped(tmp_path):
    p = write(tmp_path, HEADER + "\n100.0:1:1:0:0:3\nnan:1:1:0:0:3\n100.02:1:1:0:0:3\n")
    with pytest.raises(TofmapError, match="timestamp is not finite") as e:
        read_navdata_text(p)
    assert e.value.line == 3
    nav = read_navdata_text(p, lenient=True)
    assert len(nav.table) == 2 and nav.lines.tolist() == [2, 4]
    assert nav.report.count("navdata", "lines with a non-finite timestamp skipped") == 1


def test_empty_and_missing(tmp_path):
    with pytest.raises(TofmapError, match="empty navdata"):
        read_navdata_text(write(tmp_path, "\n# nothing\n"))
    with pytest.raises(TofmapError, match="no valid navdata samples"):
        read_navdata_text(write(tmp_path, HEADER + "\n"))
    with pytest.raises(TofmapError, match="file not found"):
        read_navdata_text(tmp_path / "absent.txt")


def test_write_read_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    n = 500
    table = pd.DataFrame({"t": 1.7e9 + np.arange(n) / 200.0, "roll": rng.normal(0, 0.1, n),
                          "az": 9.8 + rng.normal(0, 0.1, n), "gz": rng.normal(0, 1, n), "state": np.full(n, 3.0)})
    units = {"t": "s", "roll": "deg", "az": "g", "gz": "deg/s", "state": ""}
    p = tmp_path / "nav.txt"
    write_navdata_text(p, table, units)
    assert p.read_text().splitlines()[0] == "time[s]:roll[deg]:az[g]:gz[deg/s]:state"
    back = read_navdata_text(p).table
    np.testing.assert_allclose(back["t"], table["t"], atol=1e-6)
    for c in ("roll", "az", "gz"):
        np.testing.assert_allclose(back[c], table[c], rtol=1e-6, atol=1e-9)


# --- corrupted input, property-based -------------------------------------------------
COLS = ["time[s]", "roll[deg]", "ax[g]", "gz[deg/s]", "altitude[mm]"]
values = st.floats(min_value=-1e4, max_value=1e4, allow_nan=False, allow_infinity=False)
garbage = st.text(alphabet=st.sampled_from(list("abc:x#é\t -+.e,;")), min_size=0, max_size=6)


@st.composite
def corrupted_file(draw):
    """A valid file and, for some of its lines, a corruption that makes them malformed."""
    n = draw(st.integers(min_value=1, max_value=25))
    rows = [[100.0 + 0.005 * k] + [draw(values) for _ in COLS[1:]] for k in range(n)]
    lines = [":".join(repr(v) for v in r) for r in rows]
    bad = sorted(draw(st.sets(st.integers(0, n - 1), max_size=n)))
    for k in bad:
        parts = lines[k].split(":")
        kind = draw(st.sampled_from(["field", "drop", "extra", "truncate"]))
        if kind == "field":
            j = draw(st.integers(1, len(parts) - 1))
            g = draw(garbage)
            g = g if g and not _is_number(g) and ":" not in g else "x" + g.replace(":", "")
            parts[j] = g
        elif kind == "drop":
            parts.pop(draw(st.integers(0, len(parts) - 1)))
        elif kind == "extra":
            parts.insert(draw(st.integers(0, len(parts))), draw(st.sampled_from(["", "1", "x"])))
        else:
            parts = parts[: draw(st.integers(1, len(parts) - 1))]
        lines[k] = ":".join(parts)
    return rows, lines, bad


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=corrupted_file())
def test_corrupted_input_never_crashes_or_lies(tmp_path, data):
    rows, lines, bad = data
    p = tmp_path / "nav.txt"
    p.write_text(":".join(COLS) + "\n" + "\n".join(lines) + "\n")
    good = [k for k in range(len(rows)) if k not in bad]
    # strict: the first corrupted line is the error; without corruption, the exact table
    if bad:
        with pytest.raises(TofmapError) as e:
            read_navdata_text(p)
        assert e.value.line == bad[0] + 2
    # lenient: exactly the good rows, exactly their values, and the count of skipped lines
    if not good:
        with pytest.raises(TofmapError):
            read_navdata_text(p, lenient=True)
        return
    nav = read_navdata_text(p, lenient=True)
    expect = np.array([rows[k] for k in good])
    got = nav.table.to_numpy()
    scale = np.array([1.0, math.pi / 180, STANDARD_GRAVITY, math.pi / 180, 1e-3])
    np.testing.assert_allclose(got, expect * scale, rtol=1e-12, atol=1e-12)
    assert nav.report.count("navdata", "malformed lines skipped") == len(bad)
    assert nav.lines.tolist() == [k + 2 for k in good]


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(blob=st.binary(max_size=300))
def test_arbitrary_bytes_raise_only_tofmap_errors(tmp_path, blob):
    p = tmp_path / "nav.txt"
    p.write_bytes(b"time[s]:ax[g]\n" + blob)
    for lenient in (False, True):
        try:
            nav = read_navdata_text(p, lenient=lenient)
        except TofmapError:
            continue
        assert list(nav.table.columns) == ["t", "ax"]
        assert np.isfinite(nav.t).all()
