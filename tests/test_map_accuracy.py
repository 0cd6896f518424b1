"""Map accuracy and completeness against the true surface (tofmap.evaluation.map_accuracy)."""
from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import open3d as o3d
import pytest
from scipy.spatial.transform import Rotation

from demo_runs import DEMO, ROOT, copy_run, demo_run
from tofmap.evaluation.map_accuracy import (evaluate_map, map_accuracy, raycasting_scene, sample_surface,
                                            visible_mask)
from tofmap.errors import TofmapError
from tofmap.evaluation.run import format_evaluation
from tofmap.export import write_point_cloud
from tofmap.trajectory import Trajectory

FOV, RANGE = (62.0, 45.0), (0.1, 4.0)


def box(lo, hi) -> o3d.geometry.TriangleMesh:
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    return o3d.geometry.TriangleMesh.create_box(*(hi - lo)).translate(lo)


def floor(half: float = 3.0) -> o3d.geometry.TriangleMesh:
    """The square z = 0, |x|, |y| ≤ half, facing up."""
    v = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]], float)
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(v), o3d.utility.Vector3iVector([[0, 1, 2], [0, 2, 3]]))


def looking_down(height: float = 2.0) -> np.ndarray:
    """A camera pose T_WC at (0, 0, height) with its optical axis (z_C) along −z_W."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", 180, degrees=True).as_matrix()
    T[:3, 3] = [0, 0, height]
    return T[None]


def test_surface_samples_lie_on_the_mesh_uniformly():
    mesh = box((0, 0, 0), (2, 1, 0.5))
    pts, normals = sample_surface(mesh, spacing_m=0.02)
    area = 2 * (2 * 1 + 2 * 0.5 + 1 * 0.5)
    assert len(pts) == round(area / 0.02 ** 2)
    d = raycasting_scene(mesh).compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy()
    assert d.max() < 1e-5
    top = np.isclose(pts[:, 2], 0.5)
    assert top.mean() == pytest.approx(2.0 / area, abs=0.01)  # share of the samples = share of the area
    np.testing.assert_allclose(normals[top], [[0, 0, 1]] * top.sum(), atol=1e-9)


def test_visibility_field_of_view_range_and_occlusion():
    scene_mesh = floor() + box((-0.25, -0.25, 1.0), (0.25, 0.25, 1.1))  # a board between camera and floor
    scene = raycasting_scene(scene_mesh)
    pts = np.array([[0.0, 0.0, 0.0],     # under the board: hidden
                    [0.9, 0.3, 0.0],     # in view, its ray passes beside the board
                    [2.5, 0.0, 0.0],     # outside the 62° × 45° view (needs |x| ≤ 1.2 m at 2 m)
                    [0.0, 0.7, 0.0],     # inside vertically (|y| ≤ 0.83 m)
                    [0.0, 0.9, 0.0]])    # outside vertically
    seen = visible_mask(pts, scene, looking_down(), FOV, RANGE)
    assert seen.tolist() == [False, True, False, True, False]
    assert not visible_mask(pts, scene, looking_down(), FOV, (0.1, 1.9)).any()  # all beyond range
    up = np.array([[0, 0, 1.0]] * len(pts))
    np.testing.assert_array_equal(visible_mask(pts, scene, looking_down(), FOV, RANGE, up), seen)
    assert not visible_mask(pts, scene, looking_down(), FOV, RANGE, -up).any()  # back faces


def test_a_map_on_the_surface_is_accurate_and_complete_and_a_shift_shows_in_full():
    mesh = floor()
    pose = looking_down()
    surface, _ = sample_surface(mesh, 0.01, seed=5)
    in_view = visible_mask(surface, raycasting_scene(mesh), pose, FOV, RANGE)
    exact = map_accuracy(surface[in_view], mesh, pose, FOV, RANGE)
    assert exact["accuracy_mean_m"] < 1e-5 and exact["accuracy_p90_m"] < 1e-5
    assert exact["completeness_2cm"] == 1.0 and exact["completeness_5cm"] == 1.0
    shifted = map_accuracy(surface[in_view] + [0, 0, 0.03], mesh, pose, FOV, RANGE)
    assert shifted["accuracy_mean_m"] == pytest.approx(0.03, abs=1e-6)
    assert shifted["accuracy_p90_m"] == pytest.approx(0.03, abs=1e-6)
    assert shifted["completeness_2cm"] == 0.0 and shifted["completeness_5cm"] == 1.0
    # half the view unmapped: half complete
    half = surface[in_view]
    half = half[half[:, 0] < 0]
    assert map_accuracy(half, mesh, pose, FOV, RANGE)["completeness_2cm"] == pytest.approx(0.5, abs=0.02)


@pytest.mark.slow
def test_true_pose_map_of_the_demo_fits_the_scene_and_a_shifted_one_does_not():
    from tofmap.demo import camera_trajectory, ground_truth_map
    from tofmap.read.recording import open_recording

    rec = open_recording(DEMO)
    gt, _ = camera_trajectory(rec)
    mesh = o3d.io.read_triangle_mesh(str(DEMO / "scene.ply"))
    pts = np.asarray(ground_truth_map(rec).points)
    true = map_accuracy(pts, mesh, gt.matrices(), FOV, RANGE)
    # raw ToF points (σ = 1 mm + 0.5 % of range: 1–2 cm at the 2.5–4 m walls, flying pixels kept)
    assert true["accuracy_median_m"] < 0.02 and true["accuracy_p90_m"] < 0.05
    assert true["completeness_2cm"] > 0.95 and true["completeness_5cm"] > 0.99
    moved = map_accuracy(pts + [0.0, 0.10, 0.0], mesh, gt.matrices(), FOV, RANGE)  # 10 cm towards the far wall
    assert moved["accuracy_mean_m"] > true["accuracy_mean_m"] + 0.03
    assert moved["completeness_2cm"] < true["completeness_2cm"] - 0.2


def test_evaluate_map_puts_the_map_into_the_scene_by_the_first_pose():
    """A run whose world is the scene's moved by a rigid T: its map and trajectory are
    moved by T⁻¹; evaluate_map must undo it and score as the map in the scene frame."""
    mesh = floor()
    gt_pose = looking_down()
    surface, _ = sample_surface(mesh, 0.01, seed=1)
    map_scene = surface[visible_mask(surface, raycasting_scene(mesh), gt_pose, FOV, RANGE)] + [0, 0, 0.01]
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("ZYX", [40, 5, -3], degrees=True).as_matrix()
    T[:3, 3] = [1.0, -2.0, 0.5]
    T_inv = np.linalg.inv(T)
    gt = Trajectory.from_matrices([0.0, 1.0], np.repeat(gt_pose, 2, axis=0))
    est = Trajectory.from_matrices([0.0, 1.0], np.repeat(T_inv @ gt_pose, 2, axis=0))
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(map_scene @ T_inv[:3, :3].T + T_inv[:3, 3]))
        write_point_cloud(Path(d) / "map.ply", cloud)
        o3d.io.write_triangle_mesh(str(Path(d) / "scene.ply"), mesh)
        res = evaluate_map(Path(d) / "map.ply", Path(d) / "scene.ply", est, gt, FOV, RANGE)
    np.testing.assert_allclose(res["T_scene_map"], T, atol=1e-9)
    assert res["accuracy_mean_m"] == pytest.approx(0.01, abs=1e-5) and res["completeness_2cm"] > 0.999


def test_a_scene_nothing_of_which_is_visible_is_an_error_naming_it(tmp_path):
    """The wrong scene.ply (here: the floor 100 m away from the true camera) has no visible
    surface, so completeness is undefined: evaluate_map says so instead of scoring it."""
    gt = Trajectory.from_matrices([0.0, 1.0], np.repeat(looking_down(), 2, axis=0))
    write_point_cloud(tmp_path / "map.ply", o3d.geometry.PointCloud(o3d.utility.Vector3dVector(
        np.random.default_rng(0).uniform(-1, 1, (500, 3)) * [1, 1, 0])))
    o3d.io.write_triangle_mesh(str(tmp_path / "scene.ply"), floor().translate([100.0, 0.0, 0.0]))
    assert map_accuracy(np.zeros((1, 3)), floor().translate([100.0, 0, 0]), gt.matrices(), FOV,
                        RANGE)["completeness_5cm"] is None  # the low-level measure: undefined, not 0
    with pytest.raises(TofmapError, match="no part of scene.ply is visible from the true poses") as exc:
        evaluate_map(tmp_path / "map.ply", tmp_path / "scene.ply", gt, gt, FOV, RANGE)
    assert str(tmp_path / "scene.ply") in str(exc.value) and "this recording's scene?" in str(exc.value)


def test_format_evaluation_shows_undefined_completeness_as_n_a():
    d = {"ate": {"alignment": {"method": "se3"}, "rmse": 0.1, "mean": 0.1, "median": 0.1, "max": 0.1},
         "rpe": {"delta": 1, "delta_unit": "frames", "translation": {"rmse": 0.01}, "rotation": {"rmse": 0.1}},
         "drift": {"drift_percent": None, "path_length_m": 0.1, "end_error_m": 0.1},
         "compared": {"association": {"mode": "interpolate", "max_dt_s": 0.02}},
         "frames_evaluated": 2, "frames_estimated": 2, "plot": None,
         "map": {"accuracy_mean_m": 0.02, "accuracy_p90_m": 0.04, "completeness_2cm": None, "completeness_5cm": None}}
    line = next(x for x in format_evaluation(d) if x.startswith("map against the scene"))
    assert "completeness n/a within 2 cm, n/a within 5 cm" in line


@pytest.mark.slow
def test_cli_evaluate_scene_writes_map_accuracy(tmp_path):
    out = copy_run(demo_run(method=1), tmp_path / "run")
    (out / "evaluation.json").unlink()  # written again by the CLI below
    cli = [sys.executable, str(ROOT / "cli.py"), "evaluate", str(out)]
    r = subprocess.run(cli + ["--scene", str(DEMO / "scene.ply"), "--no-plot"], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    m = json.loads((out / "evaluation.json").read_text())["map"]
    assert "map against the scene (first-pose aligned): accuracy mean" in r.stdout
    assert 0 < m["accuracy_mean_m"] < 0.05 and 0.5 < m["completeness_5cm"] <= 1.0
    assert m["surface_samples_visible"] > 10_000 and m["alignment"] == "first"
    r = subprocess.run(cli + ["--scene", str(tmp_path / "none.ply")], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "scene mesh not found" in r.stderr and "Traceback" not in r.stderr
    elsewhere = tmp_path / "elsewhere.ply"  # another recording's scene: nothing of it in view
    o3d.io.write_triangle_mesh(str(elsewhere), o3d.io.read_triangle_mesh(str(DEMO / "scene.ply")).translate([50, 0, 0]))
    r = subprocess.run(cli + ["--scene", str(elsewhere), "--no-plot"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert f"{elsewhere}: no part of elsewhere.ply is visible from the true poses" in r.stderr
