"""`tofmap demo` on the bundled recording: runs, writes what it says, and its map fits the scene."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import open3d as o3d

from tofmap.config import RunConfig
from tofmap.trajectory import read_tum

ROOT = Path(__file__).resolve().parents[1]


def test_demo_end_to_end(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, str(ROOT / "cli.py"), "demo", "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert f"wrote {out}/: map.ply" in r.stdout
    info = json.loads((out / "info.json").read_text())
    assert info["frames"]["count"] == 80 and info["navdata"]["rate_hz"] > 199
    cloud = o3d.io.read_point_cloud(str(out / "groundtruth_map.ply"))  # frames placed by the ground truth
    assert len(cloud.points) > 50_000
    # every mapped point lies near the true scene surface (radial noise σ = 1 mm + 0.5 % of range,
    # i.e. about 1.3 cm at 2.5 m; a wrong pose or mounting would put points decimetres off)
    mesh = o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(ROOT / "data/demo/scene.ply")))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    d = scene.compute_distance(o3d.core.Tensor(np.asarray(cloud.points, dtype=np.float32))).numpy()
    assert np.median(d) < 0.025 and np.quantile(d, 0.95) < 0.06
    # the registered model and its evaluation against the bundled ground truth
    for name in ("map.ply", "mesh.glb", "trajectory.tum", "frames.csv", "summary.json", "trajectory_top.png"):
        assert (out / name).stat().st_size > 0, name
    assert len(read_tum(out / "trajectory.tum")) == 80
    summary = json.loads((out / "summary.json").read_text())
    assert summary["method"] == 4 and summary["frames"] == 80
    assert "config.toml" in summary["files"] and "# command: tofmap demo --out" in (out / "config.toml").read_text()
    assert RunConfig.load(out / "config.toml").registration.method == 4
    evaluation = json.loads((out / "evaluation.json").read_text())
    assert evaluation["frames_evaluated"] == 80 and evaluation["rpe_rot_rmse_deg"] < 0.5
    # the map against the bundled scene.ply, found by the demo itself
    m = evaluation["map"]
    assert m["scene"] == str(ROOT / "data/demo/scene.ply") and 0 < m["accuracy_mean_m"] < 0.05
    assert 0.5 < m["completeness_5cm"] <= 1.0
    # the HTML report, its path printed (the render is switched off in tests: conftest.py)
    report = out / "report.html"
    assert f"wrote the report {report} (open it in a browser)" in r.stdout
    page = report.read_text()
    assert page.count("data:image/png;base64,") >= 5 and "Map against the scene" in page
