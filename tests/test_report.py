"""`tofmap report`: a self-contained HTML page with the run's plots embedded."""
from __future__ import annotations

import base64
import re
import subprocess
import sys

import pytest

from demo_runs import ROOT, copy_run, demo_run
from tofmap.inspect import render
from tofmap.inspect.report import write_report

IMG = re.compile(r'<img alt="([^"]*)" src="data:image/png;base64,([A-Za-z0-9+/=]+)">')


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    out = copy_run(demo_run(), tmp_path_factory.mktemp("report") / "run")
    return out, write_report(out)


def test_report_embeds_every_plot_and_references_nothing_outside(report):
    out, path = report
    assert path == out / "report.html"
    page = path.read_text()
    images = IMG.findall(page)
    pngs = sorted((out / "plots").glob("*.png"))
    # trajectory, attitude, filter, registration, map views, and the render where it works here
    assert len(images) == len(pngs) >= 5
    embedded = {base64.b64decode(data) for _, data in images}
    assert embedded == {p.read_bytes() for p in pngs}  # the same PNGs that are in OUT/plots
    assert all(b.startswith(b"\x89PNG\r\n\x1a\n") for b in embedded)
    assert not re.search(r'(src|href)="(?!data:)', page)  # readable offline: no link to a file or the web
    if len(pngs) == 5:  # the tests switch the render off (conftest.py): the report says so
        assert "perspective render: switched off (TOFMAP_RENDER=0)" in page


def test_report_holds_the_summary_evaluation_and_tables(report):
    out, path = report
    page = path.read_text()
    from tofmap.inspect.run import load_run

    run = load_run(out)
    assert "<h1>tofmap run: " in page and f"<td>{run.summary.frames}</td>" in page
    assert f"<td>{run.evaluation.ate_rmse_m:.4g}</td>" in page
    assert "Map against the scene" in page and f"<td>{run.evaluation.map['completeness_5cm']:.4g}</td>" in page
    assert page.count("<tr>") > run.summary.frames  # the per-frame table


def test_report_without_renderer_still_written_with_the_reason(tmp_path, monkeypatch):
    out = copy_run(demo_run(), tmp_path / "run")
    monkeypatch.delenv(render.SWITCH)
    monkeypatch.setattr(render, "TIMEOUT_S", 0.01)
    page = write_report(out).read_text()
    assert len(IMG.findall(page)) == 5
    assert "perspective render: open3d&#x27;s offscreen renderer did not finish within 0.01 s" in page


@pytest.mark.slow
def test_cli_report_prints_the_path_and_rejects_a_non_run(tmp_path):
    out = copy_run(demo_run(), tmp_path / "run")
    r = subprocess.run([sys.executable, str(ROOT / "cli.py"), "report", str(out), "-o", str(tmp_path / "r.html")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == f"wrote {tmp_path / 'r.html'}" and (tmp_path / "r.html").stat().st_size > 100_000
    r = subprocess.run([sys.executable, str(ROOT / "cli.py"), "report", str(tmp_path)], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert f"tofmap: error: {tmp_path}: not a tofmap run folder" in r.stderr
