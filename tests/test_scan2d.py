"""Planar matchers (PSM, ICP, the coarse search) on simulated scan pairs with known transforms,
the odometry pipeline, its outputs and the `tofmap scan2d` command."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from tofmap.cli import main
from tofmap.scan2d.coarse import coarse_candidates
from tofmap.scan2d.evaluate import consecutive_errors, end_error
from tofmap.scan2d.icp2d import ICPConfig, match_icp, rigid_transform
from tofmap.scan2d.pipeline import OdometryConfig, run_odometry
from tofmap.scan2d.psm import PSMConfig, match_psm, median_filter, project, prepare, segment_regions
from tofmap.scan2d.read.log import ScanLog
from tofmap.scan2d.read.text import write_scan_text
from tofmap.scan2d.scan import Scan, compose, relative
from tofmap.sim.scan2d import LaserConfig, lab_room, ray_cast, simulate_scan, simulate_sequence, triangle_path

#: the PSM study's three test poses (x, y, ψ): current scan in the reference frame
STUDY_POSES = [(0.45, 0.60, np.radians(45.0)), (-0.60, -0.25, np.radians(-90.0)), (-0.65, 0.60, 0.0)]
REFERENCE_POSE = np.array([0.0, 0.0, 0.0])


def pair(rel, seed=0, reference=REFERENCE_POSE):
    rng = np.random.default_rng(seed)
    return simulate_scan(reference, rng=rng), simulate_scan(compose(reference, rel), rng=rng)


def errors(est, true):
    e = relative(true, est)
    return np.hypot(e[0], e[1]), abs(np.degrees(e[2]))


# --- the simulator ---------------------------------------------------------------------------

def test_ray_cast_hits_a_wall_at_its_distance():
    wall = np.array([[[2.0, -5.0], [2.0, 5.0]]])
    r = ray_cast(wall, (0.0, 0.0, 0.0), np.array([0.0, np.arctan2(1, 2), np.pi]), 30.0)
    assert r[0] == pytest.approx(2.0) and r[1] == pytest.approx(np.hypot(2, 1)) and np.isnan(r[2])


def test_simulated_scan_is_hokuyo_like():
    cfg = LaserConfig()
    s = simulate_scan((0.0, 0.0, 0.0))
    assert len(s.ranges) == 1081 and np.degrees(s.angles[-1] - s.angles[0]) == pytest.approx(270.0)
    assert s.valid.all() and np.nanmax(s.ranges) < 6.0          # a closed room: every beam returns
    noisy = simulate_scan((0.0, 0.0, 0.0), rng=np.random.default_rng(1))
    assert np.std(noisy.ranges - s.ranges) == pytest.approx(cfg.noise_m, rel=0.15)


def test_triangle_path_is_closed():
    t, p = triangle_path()
    assert np.allclose(p[0], p[-1]) and np.all(np.diff(t) > 0)
    legs = np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1).sum()
    assert legs == pytest.approx(9.0, abs=1e-6)


# --- PSM ------------------------------------------------------------------------------------

def test_median_filter_keeps_empty_beams_and_removes_a_spike():
    r = np.array([1.0, 1.0, 5.0, 1.0, 1.0, np.nan, 2.0, 2.0])
    f = median_filter(r, 3)
    assert f[2] == 1.0 and np.isnan(f[5]) and f[6] == 2.0


def test_segmentation_breaks_at_jumps_and_gaps():
    r = np.array([1.0, 1.05, 1.1, 2.0, 2.02, np.nan, 2.0])
    assert list(segment_regions(r, 0.15)) == [0, 0, 0, 1, 1, 2, 3]


def test_projection_of_a_scan_onto_itself_is_the_identity():
    s = simulate_scan((0.0, 0.0, 0.0))
    p = prepare(s, PSMConfig(median_window=1))
    proj = project(p, (0.0, 0.0, 0.0), p)
    ok = np.isfinite(proj)
    assert ok.mean() > 0.95 and np.allclose(proj[ok], p.ranges[ok], atol=1e-9)


@pytest.mark.parametrize("rel", [(0.1, 0.05, np.radians(3.0)), (0.3, -0.2, np.radians(15.0)), STUDY_POSES[0],
                                 STUDY_POSES[2]])
def test_psm_recovers_known_transforms_from_zero(rel):
    ref, cur = pair(rel)
    m = match_psm(ref, cur)
    dt, dr = errors(m.pose, rel)
    assert m.converged and dt < 0.01 and dr < 0.3
    assert 1 <= m.iterations <= PSMConfig().max_iterations and m.time_s > 0 and m.residual_m < 0.05


def test_psm_needs_the_coarse_search_for_a_quarter_turn():
    rel = STUDY_POSES[1]
    ref, cur = pair(rel)
    dt, _ = errors(match_psm(ref, cur).pose, rel)
    assert dt > 0.2                                      # beyond the ±20° search: a wrong minimum
    m = match_psm(ref, cur, config=PSMConfig(coarse=True))
    dt, dr = errors(m.pose, rel)
    assert dt < 0.01 and dr < 0.3 and m.info["starts"] == 2


def test_psm_rejects_uneven_bearings():
    s = simulate_scan((0.0, 0.0, 0.0))
    uneven = Scan(0.0, s.angles ** 3 / s.angles.max() ** 2, s.ranges)
    with pytest.raises(ValueError, match="evenly spaced"):
        match_psm(uneven, uneven)


# --- ICP and the coarse search ---------------------------------------------------------------

def test_rigid_transform_is_exact():
    rng = np.random.default_rng(3)
    src = rng.uniform(-3, 3, (50, 2))
    pose = np.array([0.4, -0.7, 1.2])
    c, s = np.cos(pose[2]), np.sin(pose[2])
    dst = src @ np.array([[c, s], [-s, c]]) + pose[:2]
    assert np.allclose(rigid_transform(src, dst), pose)


@pytest.mark.parametrize("rel", [(0.1, 0.05, np.radians(3.0)), STUDY_POSES[2]])
def test_icp_recovers_known_transforms_from_zero(rel):
    ref, cur = pair(rel, seed=4)
    m = match_icp(ref, cur)
    dt, dr = errors(m.pose, rel)
    assert m.converged and dt < 0.01 and dr < 0.3


@pytest.mark.parametrize("rel", STUDY_POSES[:2])
def test_icp_with_the_coarse_search_recovers_the_turned_poses(rel):
    ref, cur = pair(rel, seed=5)
    assert errors(match_icp(ref, cur).pose, rel)[0] > 0.05        # the local minimum without it
    dt, dr = errors(match_icp(ref, cur, config=ICPConfig(coarse=True)).pose, rel)
    assert dt < 0.01 and dr < 0.3


def test_coarse_candidates_contain_the_truth_for_every_study_pose():
    for k, rel in enumerate(STUDY_POSES):
        ref, cur = pair(rel, seed=10 + k)
        best = coarse_candidates(ref, cur)[0]
        dt, dr = errors(best, rel)
        assert dt < 0.25 and dr < 5.0, (rel, best)


# --- pipeline, evaluation, outputs, CLI -------------------------------------------------------

@pytest.fixture(scope="module")
def triangle_log():
    t, p = triangle_path()
    keep = slice(None, None, 4)                          # 10 Hz: fewer scans, same path
    return ScanLog(Path("triangle"), "sim", simulate_sequence(t[keep], p[keep], seed=2), pose_source="ground truth")


def test_consecutive_errors_and_end_error_of_a_perfect_estimate_are_zero():
    _, p = triangle_path()
    t, r = consecutive_errors(p, p)
    assert np.allclose(t, 0) and np.allclose(r, 0) and np.allclose(end_error(p, p), 0)
    shifted = p + [0.1, 0.0, 0.0]                        # a constant offset is not a motion error
    assert np.allclose(consecutive_errors(shifted, p)[0], 0, atol=1e-12)


def test_psm_odometry_closes_the_triangle(triangle_log):
    r = run_odometry(triangle_log, OdometryConfig(matcher="psm", coarse="off"))
    gt = np.array([s.pose for s in triangle_log.scans])
    e = end_error(r.poses, gt)
    assert np.hypot(e[0], e[1]) < 0.03 and abs(np.degrees(e[2])) < 1.0
    assert 20 < r.is_key.sum() < len(gt) and all(m.converged for m in r.matches[1:])


def test_noisy_prior_is_used_and_reproducible(triangle_log):
    cfg = OdometryConfig(matcher="icp", odom_noise=(0.05, np.radians(2.0)), seed=3, keyscan=False)
    a, b = run_odometry(triangle_log, cfg), run_odometry(triangle_log, cfg)
    assert np.array_equal(a.priors, b.priors) and not cfg.uses_coarse()
    steps = np.array([relative(triangle_log.scans[k - 1].pose, triangle_log.scans[k].pose)
                      for k in range(1, len(triangle_log))])
    noise = a.priors[1:] - steps
    assert np.std(noise[:, :2]) == pytest.approx(0.05, rel=0.2)
    gt = np.array([s.pose for s in triangle_log.scans])
    assert np.max(consecutive_errors(a.poses, gt)[0]) < 0.01     # the matcher, not the noisy prior, wins


def _cli(args, capsys):
    main([str(a) for a in args])
    return capsys.readouterr().out


def test_cli_on_a_text_log_writes_every_output(tmp_path, triangle_log, capsys):
    log = tmp_path / "tri.txt"
    write_scan_text(log, triangle_log.scans[:60], comment="simulated triangle")
    out = tmp_path / "out"
    text = _cli(["scan2d", log, "--matcher", "psm", "-o", out, "--coarse", "off"], capsys)
    assert "wrote" in text and "consecutive RPE" in text
    for name in ["trajectory.tum", "scans.csv", "map.pgm", "map.yaml", "map.png", "summary.json"]:
        assert (out / name).exists(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scans"] == 60 and summary["against_logged_poses"]["rpe_consecutive"]["trans_rmse_m"] < 0.01
    tum = np.loadtxt(out / "trajectory.tum")
    assert tum.shape == (60, 8) and np.allclose(tum[:, 3], 0.0)
    yaml = (out / "map.yaml").read_text()
    for key in ["image: map.pgm", "resolution:", "origin:", "negate: 0", "occupied_thresh:", "free_thresh:"]:
        assert key in yaml
    header = (out / "map.pgm").read_bytes()[:2]
    assert header == b"P5"


def test_cli_map_marks_the_room_walls(tmp_path, triangle_log, capsys):
    log = tmp_path / "tri.txt"
    write_scan_text(log, triangle_log.scans[:40])
    out = tmp_path / "out"
    _cli(["scan2d", log, "--matcher", "icp", "-o", out, "--odom-noise", "0.02,1"], capsys)
    yaml = dict(line.split(": ", 1) for line in (out / "map.yaml").read_text().splitlines())
    res = float(yaml["resolution"])
    ox, oy, _ = json.loads(yaml["origin"])
    raw = (out / "map.pgm").read_bytes()
    parts = raw.split(b"\n", 4)
    w, h = (int(v) for v in parts[2].split())
    img = np.frombuffer(parts[4], np.uint8).reshape(h, w)
    occupied = np.argwhere(img == 0)
    x = ox + (occupied[:, 1] + 0.5) * res
    y = oy + (h - 1 - occupied[:, 0] + 0.5) * res
    # occupied cells lie on the room's segments (within two cells)
    segs = lab_room()
    a, b = segs[:, 0], segs[:, 1]
    pts = np.column_stack([x, y])[:, None, :]
    u = np.clip(np.einsum("nmk,mk->nm", pts - a, b - a) / np.einsum("mk,mk->m", b - a, b - a), 0, 1)
    d = np.linalg.norm(pts - (a + u[..., None] * (b - a)), axis=2).min(axis=1)
    assert len(d) > 200 and np.mean(d < 2 * res) > 0.95
    assert (img == 254).sum() > 10 * len(d)              # free space in between


def test_cli_errors_are_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("0.0 -1.0 0.01 1.0 1.0 1.0\n0.1 -1.0 0.01 1.0 x 1.0\n")
    with pytest.raises(SystemExit) as exc:
        main(["scan2d", str(bad), "-o", str(tmp_path / "o")])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "bad.txt, line 2, field 'range 2'" in err and "Traceback" not in err
    with pytest.raises(SystemExit):
        main(["scan2d", str(bad), "-o", str(tmp_path / "o"), "--odom-noise", "big"])
    assert "--odom-noise 'big'" in capsys.readouterr().err


def test_cli_lines_matcher_writes_the_line_map(tmp_path, triangle_log, capsys):
    log = tmp_path / "tri.txt"
    write_scan_text(log, triangle_log.scans[:30])
    out = tmp_path / "out"
    _cli(["scan2d", log, "--matcher", "lines", "-o", out, "--coarse", "off"], capsys)
    svg = (out / "lines.svg").read_text()
    assert svg.startswith("<?xml") or "<svg" in svg[:200]
    assert svg.count("<line") > 10
