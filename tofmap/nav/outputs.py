"""The fused navigation states as a table file (CSV or Parquet): ``nav_states.csv``."""
from __future__ import annotations

import re
from pathlib import Path

from tofmap.atomic import atomic_path
from tofmap.errors import TofmapError
from tofmap.nav.inputs import NavResult

#: rows of nav_states.csv formatted at a time
STATES_CSV_ROWS = 10_000


def write_states(path: Path, result: NavResult) -> None:
    """States table as CSV, or Parquet for a ``.parquet`` path (needs pyarrow)."""
    if path.suffix == ".parquet":
        import importlib

        try:
            importlib.import_module("pyarrow")
        except ImportError:
            raise TofmapError("writing Parquet needs pyarrow (pip install pyarrow); or use a .csv name",
                              path=path) from None
        with atomic_path(path) as tmp:
            result.states.to_parquet(tmp, index=False)
    else:
        # in blocks of rows, so that the formatted text is never held whole
        st = result.states
        with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
            f.write(",".join(st.columns) + "\n")
            for a in range(0, len(st), STATES_CSV_ROWS):
                f.write(_csv_rows(st.iloc[a:a + STATES_CSV_ROWS]))


def _csv_rows(table) -> str:
    """The rows of a states table as CSV text, as pandas' ``to_csv(float_format="%.9g")``
    writes them (NaN empty) with ``t`` (Unix time, ~1.7e9 s: microseconds need 16 digits)
    to 6 decimals, but one format per row instead of pandas' per value (3× faster)."""
    kinds = [table[c].dtype.kind for c in table.columns]
    fmt = ",".join("%.6f" if c == "t" else "%.9g" if k == "f" else "%d" if k in "iu" else "%s"
                   for c, k in zip(table.columns, kinds))
    text = "".join(fmt % row + "\n" for row in zip(*(table[c].tolist() for c in table.columns)))
    has_nan = bool(table.select_dtypes("float").isna().to_numpy().any())
    return re.sub(r"(^|,)nan(?=,|$)", r"\1", text, flags=re.M) if has_nan else text
