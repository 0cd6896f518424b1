"""examples/inspect.ipynb runs end to end (nbclient, a fresh kernel), so it cannot rot.

It is given the session's runs of the bundled recording (tests/demo_runs.py) through
TOFMAP_NOTEBOOK_RUNS, so it copies them instead of registering again; the render is
switched off (conftest.py) and the kernel inherits that."""
from __future__ import annotations

import time

import nbformat
import pytest
from nbclient import NotebookClient

from demo_runs import ROOT, demo_run

NOTEBOOK = ROOT / "examples" / "inspect.ipynb"


@pytest.mark.slow
def test_inspect_notebook_runs_end_to_end(tmp_path, monkeypatch):
    prepared = tmp_path / "prepared"
    prepared.mkdir()
    for m in (1, 2, 3, 4):
        (prepared / f"method{m}").symlink_to(demo_run(m), target_is_directory=True)
    monkeypatch.setenv("TOFMAP_NOTEBOOK_RUNS", str(prepared))
    monkeypatch.setenv("TMPDIR", str(tmp_path))  # the notebook's temporary run folders go here
    nb = nbformat.read(NOTEBOOK, as_version=4)
    assert not any(c.get("outputs") for c in nb.cells if c.cell_type == "code"), "commit the notebook without outputs"
    started = time.perf_counter()
    NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}}).execute()
    print(f"the notebook ran in {time.perf_counter() - started:.1f} s")
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(images) >= 6  # trajectory, attitude, registration, filter, map views, comparison
    text = "".join(o.get("text", "") for o in outputs)
    for m in (1, 2, 3, 4):
        assert f"method {m}: copied from {prepared}" in text
    assert "no perspective render: switched off (TOFMAP_RENDER=0)" in text
    assert "report.html" in text
    tables = [o["data"]["text/html"] for o in outputs if "text/html" in o.get("data", {})]
    assert any("ATE RMSE m" in t and "complete 5 cm" in t for t in tables)  # the comparison table
    assert list(tmp_path.glob("tofmap-inspect-*/method4/report.html"))
    assert not (demo_run(4) / "report.html").exists()  # the shared runs were copied, not written into
