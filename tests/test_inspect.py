"""tofmap.load_run / compare_runs and the run plots, on runs of the bundled recording."""
from __future__ import annotations

import json
import logging
import re

import numpy as np
import pandas as pd
import pytest
from matplotlib.image import imread

import tofmap
from tofmap.evaluation.run import ALIGNMENT_NAMES
from demo_runs import copy_run, demo_run
from tofmap.errors import TofmapError
from tofmap.evaluation.trajectory import error_statistics
from tofmap.inspect import render
from tofmap.inspect.run import Evaluation, PlotFile, Summary
from tofmap.trajectory import read_tum


def test_load_run_errors_on_a_folder_that_is_not_a_run(tmp_path):
    (tmp_path / "notes.txt").write_text("not a run")
    with pytest.raises(TofmapError) as exc:
        tofmap.load_run(tmp_path)
    msg = str(exc.value)
    assert str(tmp_path) in msg and "summary.json, trajectory.tum, frames.csv missing" in msg
    with pytest.raises(TofmapError, match="not a folder"):
        tofmap.load_run(tmp_path / "notes.txt")


def test_load_run_names_the_one_missing_file_and_bad_json(tmp_path):
    out = copy_run(demo_run(), tmp_path / "run")
    (out / "frames.csv").unlink()
    with pytest.raises(TofmapError, match=r"frames\.csv missing") as exc:
        tofmap.load_run(out)
    assert "summary.json" not in str(exc.value).split(":")[-1].split("(")[0]
    out2 = copy_run(demo_run(), tmp_path / "run2")
    (out2 / "summary.json").write_text("{not json")
    with pytest.raises(TofmapError, match="not valid JSON") as exc:
        tofmap.load_run(out2)
    assert "summary.json" in str(exc.value)
    (out2 / "summary.json").write_text(json.dumps({"method": 4}))
    with pytest.raises(TofmapError, match="'frames'"):
        tofmap.load_run(out2)


def _broken_run(tmp_path, name, edit):
    out = copy_run(demo_run(), tmp_path / name)
    edit(out)
    return out


def test_load_run_rejects_malformed_files_naming_the_file_and_the_fault(tmp_path):
    frames = pd.read_csv(demo_run() / "frames.csv")
    evaluation = json.loads((demo_run() / "evaluation.json").read_text())
    cases = {
        "evaluation.json": [  # (what is written, what the error says)
            (json.dumps([1, 2]), "a JSON list, expected an object"),
            (json.dumps(evaluation | {"ate_rmse_m": "big"}), "not a number"),
            (json.dumps({k: v for k, v in evaluation.items() if k != "frames_evaluated"}), "'frames_evaluated' missing"),
            (json.dumps(evaluation | {"map": {"accuracy_mean_m": 0.02}}), "'map' lacks accuracy_median_m"),
            (json.dumps(evaluation | {"map": [0.02]}), "field 'map' is not an object"),
        ],
        "frames.csv": [
            (",".join(frames.columns) + "\n", "a header but no rows"),
            ("", "not a readable CSV table"),
            (frames.drop(columns=["icp_accepted", "fitness"]).to_csv(index=False),
             "column(s) fitness, icp_accepted missing"),
        ],
        "nav_states.csv": [("t,roll\n1,0\n", "column(s) x, y, z, qx, qy, qz, qw missing")],
        "summary.json": [(json.dumps(["method", 4]), "not a tofmap run summary")],
    }
    for k, (name, variants) in enumerate(cases.items()):
        for i, (text, says) in enumerate(variants):
            out = _broken_run(tmp_path, f"{k}_{i}", lambda o: (o / name).write_text(text))
            with pytest.raises(TofmapError) as exc:
                tofmap.load_run(out)
            assert str(exc.value).startswith(f"{out / name}: ") and says in str(exc.value), (name, str(exc.value))


def test_load_run_reads_every_part_typed():
    out = demo_run()
    run = tofmap.load_run(out)
    s = json.loads((out / "summary.json").read_text())
    assert isinstance(run.summary, Summary) and run.summary.raw == s
    assert run.summary.method == 4 and run.summary.frames == 80
    assert run.summary.frames_per_second == s["frames_per_second"] > 0 and run.summary.peak_rss_mb > 0
    assert isinstance(run.frames, pd.DataFrame) and len(run.frames) == 80
    assert {"fitness", "rmse_m", "icp_accepted", "source"} <= set(run.frames.columns)
    traj = read_tum(out / "trajectory.tum")
    assert list(run.trajectory.columns) == ["t", "x", "y", "z", "qx", "qy", "qz", "qw"]
    np.testing.assert_allclose(run.trajectory[["x", "y", "z"]].to_numpy(), traj.positions)
    # frames.csv and nav_states.csv keep the Unix-time stamps to the microsecond
    np.testing.assert_allclose(run.frames["t"].to_numpy(), traj.t, rtol=0, atol=2e-6)
    nav_t = run.nav_states["t"].to_numpy()
    assert np.all(np.diff(nav_t) > 0) and np.median(np.diff(nav_t)) == pytest.approx(0.005, abs=5e-4)
    np.testing.assert_allclose(nav_t, read_tum(out / "nav_trajectory.tum").t, rtol=0, atol=2e-6)
    assert isinstance(run.evaluation, Evaluation) and run.evaluation.map is not None
    assert len(run.map.points) == run.summary.map_points
    assert len(run.mesh.faces) > 1000
    assert run.groundtruth_map is None  # only the demo writes it


def test_aligned_trajectory_is_the_evaluations():
    run = tofmap.load_run(demo_run())
    aligned, truth, how = run.aligned_trajectory()
    err = np.linalg.norm(aligned.positions - truth.positions, axis=1)
    assert error_statistics(err)["rmse"] == pytest.approx(run.evaluation.ate_rmse_m, rel=1e-9)
    assert how == ALIGNMENT_NAMES[run.evaluation.raw["ate"]["alignment"]["method"]] + "-aligned"


def test_run_without_recording_has_no_ground_truth_plots(tmp_path):
    out = copy_run(demo_run(), tmp_path / "run")
    s = json.loads((out / "summary.json").read_text())
    s["recording"] = str(tmp_path / "moved-away")
    (out / "summary.json").write_text(json.dumps(s))
    run = tofmap.load_run(out)
    assert run.recording is None and run.aligned_trajectory() is None
    assert run.plot_attitude(tmp_path / "a.png") is None and run.plot_filter(tmp_path / "f.png") is None
    assert imread(run.plot_trajectory(tmp_path / "t.png").path).shape[:2] == (600, 1300)


@pytest.mark.slow
def test_every_plot_is_a_png_of_its_size(tmp_path):
    run = tofmap.load_run(copy_run(demo_run(), tmp_path / "run"))  # the default place below is written into
    sizes = {"plot_trajectory": (600, 1300), "plot_attitude": (1000, 1100), "plot_filter": (450, 1000),
             "plot_registration": (800, 1300), "plot_map": (600, 1300)}
    for name, shape in sizes.items():
        plot = getattr(run, name)(tmp_path / f"{name}.png")
        assert isinstance(plot, PlotFile), name
        assert plot._repr_png_()[:8] == b"\x89PNG\r\n\x1a\n"
        img = imread(plot.path)
        assert img.shape[:2] == shape, name
        assert img[..., :3].std() > 0.05, f"{name} is blank"
    assert run.plot_trajectory().path == run.path / "plots" / "trajectory.png"  # the default place


def test_attitude_plot_says_when_the_navigation_does_not_cover_the_frames(tmp_path, monkeypatch):
    import tofmap.nav.plots

    drawn = {}

    def capture(t, sources, truth, path, align=None, title=None):
        drawn.update(sources=set(sources), title=title)
        return path

    monkeypatch.setattr(tofmap.nav.plots, "plot_attitude_vs_truth", capture)
    out = copy_run(demo_run(), tmp_path / "run")
    tofmap.load_run(out).plot_attitude(tmp_path / "a.png")
    assert drawn["sources"] == {"registration", "navigation"} and "not drawn" not in drawn["title"]
    nav = pd.read_csv(out / "nav_states.csv")
    nav.iloc[: len(nav) // 2].to_csv(out / "nav_states.csv", index=False)  # the navigation stops half-way
    tofmap.load_run(out).plot_attitude(tmp_path / "a.png")
    assert drawn["sources"] == {"registration"}
    assert re.search(r"navigation not drawn: nav_states\.csv covers \d+ of 80 frames", drawn["title"])


def test_compare_runs_table_and_overlay(tmp_path):
    m1 = copy_run(demo_run(method=1), tmp_path / "m1")  # evaluated without the scene:
    ev1 = json.loads((m1 / "evaluation.json").read_text())
    del ev1["map"]
    (m1 / "evaluation.json").write_text(json.dumps(ev1))
    runs = [tofmap.load_run(demo_run()), m1]
    cmp = tofmap.compare_runs(runs)
    assert list(cmp.table["method"]) == [4, 1]
    assert cmp.table["ATE RMSE m"].iloc[1] == ev1["ate_rmse_m"]
    assert cmp.table["complete 5 cm"].iloc[0] == runs[0].evaluation.map["completeness_5cm"]
    assert pd.isna(cmp.table["complete 5 cm"].iloc[1])  # evaluated without the scene
    assert imread(cmp.plot_trajectories(tmp_path / "cmp.png").path).shape[:2] == (600, 1300)
    with pytest.raises(TofmapError):
        tofmap.compare_runs([tmp_path])


def test_perspective_render_falls_back_with_a_logged_reason(tmp_path, caplog, monkeypatch):
    cloud = demo_run() / "map.ply"
    png, reason = render.render_perspective(cloud, tmp_path / "r.png")  # TOFMAP_RENDER=0 (conftest)
    assert png is None and reason == "switched off (TOFMAP_RENDER=0)" and not (tmp_path / "r.png").exists()
    monkeypatch.delenv(render.SWITCH)
    monkeypatch.setattr(render, "TIMEOUT_S", 0.01)
    with caplog.at_level(logging.WARNING, logger="tofmap.inspect.render"):
        png, reason = render.render_perspective(cloud, tmp_path / "r.png")
    assert png is None and "did not finish within 0.01 s" in reason and reason in caplog.text
    monkeypatch.setattr(render, "TIMEOUT_S", 120.0)
    (tmp_path / "empty.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nend_header\n")
    png, reason = render.render_perspective(tmp_path / "empty.ply", tmp_path / "r.png")
    assert png is None and "no points to render" in reason and not (tmp_path / "r.png").exists()


@pytest.mark.slow
def test_perspective_render_draws_the_map_where_the_renderer_works(tmp_path, monkeypatch):
    """The one test that runs the real renderer (the others switch it off: conftest.py)."""
    monkeypatch.delenv(render.SWITCH)
    png, reason = render.render_perspective(demo_run() / "map.ply", tmp_path / "r.png")
    if png is None:
        pytest.skip(f"open3d's offscreen renderer does not work on this machine: {reason}")
    img = imread(png)
    assert img.shape[:2] == (render.HEIGHT, render.WIDTH)
    np.testing.assert_allclose(img[0, 0, :3], 1.0, atol=0.01)  # white: no tone mapping (post-processing off)
    background = np.all(np.abs(img[..., :3] - img[0, 0, :3]) < 0.02, axis=-1)
    assert 0.02 < 1 - background.mean() < 0.9  # the map covers part of the picture
