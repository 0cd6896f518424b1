"""Line extraction, line-segment scan matching and the line map, against known geometry.

Scans come from a small ray caster over a polygon room built here (walls, a box, a slanted
panel), Hokuyo-like: 270° in 0.25° steps, Gaussian range noise."""
from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tofmap.scan2d.linemap import LineMap, write_svg
from tofmap.scan2d.lines import LineConfig, extract_segments, fit_line, match_lines, match_segments
from tofmap.scan2d.scan import Scan, compose, relative
from tofmap.units import wrap_angle

ANGLES = np.radians(np.arange(-135.0, 135.0 + 1e-9, 0.25))


def _polygon(*corners):
    return [(corners[k], corners[(k + 1) % len(corners)]) for k in range(len(corners))]


# an L-shaped room, a box and a slanted panel (world frame, metres)
ROOM = np.array(_polygon((-3.5, -2.5), (3.5, -2.5), (3.5, 1.0), (2.0, 1.0), (2.0, 2.5), (-3.5, 2.5))
                + _polygon((0.8, -1.2), (1.4, -1.2), (1.4, -0.6), (0.8, -0.6))
                + [((-2.5, 0.5), (-1.5, 1.5))], dtype=float)


def _ray_cast(walls: np.ndarray, pose, angles=ANGLES) -> np.ndarray:
    """Range (m) along each beam from pose (x, y, ψ) to the nearest wall; NaN if none."""
    d = np.column_stack([np.cos(angles + pose[2]), np.sin(angles + pose[2])])
    a, e = walls[:, 0], walls[:, 1] - walls[:, 0]
    w = a - np.asarray(pose[:2])
    den = d[:, None, 1] * e[None, :, 0] - d[:, None, 0] * e[None, :, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[None, :, 1] * e[None, :, 0] - w[None, :, 0] * e[None, :, 1]) / den
        u = (d[:, None, 0] * w[None, :, 1] - d[:, None, 1] * w[None, :, 0]) / den
    hit = (np.abs(den) > 1e-12) & (t > 1e-9) & (u >= 0) & (u <= 1)
    t = np.where(hit, t, np.inf).min(axis=1)
    return np.where(t <= 30.0, t, np.nan)


def test_the_ray_caster_hits_the_room_walls():
    r = _ray_cast(ROOM, (0.0, 0.0, 0.0))
    beam = {deg: int(np.argmin(np.abs(ANGLES - np.radians(deg)))) for deg in (0.0, 90.0, -90.0)}
    assert r[beam[0.0]] == pytest.approx(3.5) and r[beam[90.0]] == pytest.approx(2.5)
    assert r[beam[-90.0]] == pytest.approx(2.5)
    # turned by 90°, the scanner's forward beam looks along world +y
    assert _ray_cast(ROOM, (0.0, 0.0, np.pi / 2))[beam[0.0]] == pytest.approx(2.5)


def _scan(pose, rng, walls=ROOM, noise=0.01) -> Scan:
    r = _ray_cast(walls, pose)
    return Scan(0.0, ANGLES, r + rng.normal(0.0, noise, r.shape), pose=np.asarray(pose, dtype=float))


def _sample_polyline(corners, spacing, rng, noise):
    pts = []
    for p, q in zip(corners[:-1], corners[1:]):
        p, q = np.asarray(p, float), np.asarray(q, float)
        n = int(np.hypot(*(q - p)) / spacing)
        pts.append(p + (q - p) * (np.arange(n) / n)[:, None])
    pts = np.vstack(pts)
    return pts + rng.normal(0.0, noise, pts.shape)


def _line_of(p, q):
    """Normal form (ρ ≥ 0, α) of the line through p and q."""
    d = (np.asarray(q) - p) / np.hypot(*(np.asarray(q) - p))
    n = np.array([-d[1], d[0]])
    rho = float(n @ p)
    return (rho, np.arctan2(n[1], n[0])) if rho >= 0 else (-rho, np.arctan2(-n[1], -n[0]))


# ---------------------------------------------------------------- extraction

def test_extraction_recovers_the_edges_of_known_polylines():
    rng = np.random.default_rng(0)
    corners = [(-1.0, 2.0), (2.0, 2.0), (2.0, 0.5), (3.5, -1.0)]
    far = [(-3.0, -4.0), (-1.0, -5.0)]          # after a range jump
    stub = [(4.0, -3.0), (4.03, -3.03)]         # a few points only: dropped
    pts = np.vstack([_sample_polyline(corners + [(3.5, -1.0 - 1e-9)], 0.01, rng, 0.005),
                     _sample_polyline(far, 0.01, rng, 0.005), _sample_polyline(stub, 0.01, rng, 0.005)])
    segs = extract_segments(pts)
    truth = list(zip(corners[:-1], corners[1:])) + [tuple(far)]
    assert len(segs) == len(truth)
    for seg, (p, q) in zip(segs, truth):           # in scan order
        rho, alpha = _line_of(p, q)
        assert abs(seg.rho - rho) < 0.01
        assert abs(wrap_angle(seg.alpha - alpha)) < np.radians(1.0)
        assert np.hypot(*(seg.start - p)) < 0.05 and np.hypot(*(seg.end - q)) < 0.05
        assert abs(seg.length - np.hypot(*(np.subtract(q, p)))) < 0.08
        np.testing.assert_allclose(seg.centroid, pts[seg.first:seg.last + 1].mean(axis=0), atol=1e-9)
        assert seg.n_points == seg.last - seg.first + 1
    firsts = [s.first for s in segs]
    assert firsts == sorted(firsts)


@pytest.mark.parametrize("gap, expected", [(0.2, 1), (1.0, 2)])
def test_collinear_pieces_merge_across_a_small_gap_only(gap, expected):
    rng = np.random.default_rng(1)
    left = _sample_polyline([(-2.0, 2.0), (-0.5, 2.0)], 0.01, rng, 0.005)
    right = _sample_polyline([(-0.5 + gap, 2.0), (2.0, 2.0)], 0.01, rng, 0.005)
    segs = extract_segments(np.vstack([left, right]))
    assert len(segs) == expected
    assert sum(s.n_points for s in segs) == len(left) + len(right)


@settings(max_examples=30, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(-5.0, 5.0), st.integers(3, 200))
def test_total_least_squares_fit_of_exact_points(angle, offset, n):
    d = np.array([np.cos(angle), np.sin(angle)])
    normal = np.array([-d[1], d[0]])
    pts = offset * normal + np.linspace(-1.0, 2.0, n)[:, None] * d
    c, fitted, rms = fit_line(pts)
    assert abs(abs(fitted @ normal) - 1.0) < 1e-9
    assert rms < 1e-6          # the square root of a rounding-level eigenvalue
    np.testing.assert_allclose(c @ normal, offset, atol=1e-9)


# ---------------------------------------------------------------- matching

REF_POSE = np.array([-0.4, -0.3, 0.2])


@pytest.mark.parametrize("delta", [(0.05, 0.02, 0.03), (0.15, -0.10, 0.10), (-0.20, 0.10, -0.15), (0.30, 0.0, 0.0)])
def test_match_lines_recovers_known_transforms(delta):
    rng = np.random.default_rng(2)
    ref = _scan(REF_POSE, rng)
    cur = _scan(compose(REF_POSE, delta), rng)
    m = match_lines(ref, cur)
    err = m.pose - np.asarray(delta)
    assert np.hypot(err[0], err[1]) < 0.01 and abs(wrap_angle(err[2])) < np.radians(0.3)
    assert m.converged and m.info["matched"] >= 5 and m.info["segments_constrained"]
    assert m.info["segments_ref"] >= m.info["matched"] and m.residual_m < 0.03
    assert m.iterations > 0 and m.time_s > 0


def test_closed_form_stage_alone_recovers_the_transform():
    rng = np.random.default_rng(3)
    delta = (0.12, 0.08, -0.07)
    ref = _scan(REF_POSE, rng)
    cur = _scan(compose(REF_POSE, delta), rng)
    m = match_lines(ref, cur, config=LineConfig(refine="off"))
    err = m.pose - np.asarray(delta)
    assert np.hypot(err[0], err[1]) < 0.01 and abs(wrap_angle(err[2])) < np.radians(0.3)
    assert "icp_pairs" not in m.info and m.info["segment_rms_m"] < 0.02 and m.converged
    # "auto" leaves a pose the segments settle alone; "always" refines it by ICP
    assert not match_lines(ref, cur).info["refined"]
    always = match_lines(ref, cur, config=LineConfig(refine="always"))
    assert always.info["refined"] and always.info["icp_pairs"] > 500
    err = always.pose - np.asarray(delta)
    assert np.hypot(err[0], err[1]) < 0.01 and abs(wrap_angle(err[2])) < np.radians(0.3)


def test_a_large_motion_is_recovered_from_a_rough_initial_guess():
    rng = np.random.default_rng(4)
    delta = np.array([0.6, -0.4, np.radians(35.0)])
    ref = _scan(REF_POSE, rng)
    cur = _scan(compose(REF_POSE, delta), rng)
    m = match_lines(ref, cur, initial=delta + [0.1, 0.1, np.radians(5.0)])
    err = m.pose - delta
    assert np.hypot(err[0], err[1]) < 0.01 and abs(wrap_angle(err[2])) < np.radians(0.3)


def test_a_clockwise_scan_matches_like_a_counter_clockwise_one():
    rng = np.random.default_rng(4)
    delta = np.array([0.6, -0.4, np.radians(35.0)])
    ref = _scan(REF_POSE, rng)
    cur = _scan(compose(REF_POSE, delta), rng)
    initial = delta + [0.1, 0.1, np.radians(5.0)]

    def flip(s):
        return Scan(s.timestamp, s.angles[::-1].copy(), s.ranges[::-1].copy())

    ccw = match_lines(ref, cur, initial=initial, config=LineConfig(refine="off"))
    cw = match_lines(flip(ref), flip(cur), initial=initial, config=LineConfig(refine="off"))
    assert cw.info["matched"] == ccw.info["matched"] >= 5
    np.testing.assert_allclose(cw.pose, ccw.pose, atol=2e-3)


def test_coarse_search_recovers_the_studys_test_pose_from_zero():
    rng = np.random.default_rng(5)
    delta = np.array([0.45, 0.60, np.radians(45.0)])
    ref = _scan((0.0, 0.0, 0.0), rng)
    cur = _scan(delta, rng)
    m = match_lines(ref, cur, config=LineConfig(coarse=True))
    err = m.pose - delta
    assert np.hypot(err[0], err[1]) < 0.01 and abs(wrap_angle(err[2])) < np.radians(0.3)
    assert m.info["starts"] > 1


def test_segment_matching_applies_the_criteria():
    rng = np.random.default_rng(6)
    corners = [(-1.0, 2.0), (2.0, 2.0), (2.0, 0.5), (3.5, -1.0)]
    segs = extract_segments(_sample_polyline(corners, 0.01, rng, 0.003))
    assert len(segs) == 3
    step = np.radians(0.25)
    # the same segments seen from a pose 2 cm / 0.6° away, with that pose as the guess
    pose = np.array([0.02, -0.01, 0.01])
    seen = [s.transformed(relative(pose, np.zeros(3))) for s in segs]
    assert match_segments(segs, seen, pose, step, LineConfig()) == [(0, 0), (1, 1), (2, 2)]
    # a guess 1.5 m off moves the centroids beyond the distance criterion: no pair
    assert match_segments(segs, seen, pose + [1.5, 0.0, 0.0], step, LineConfig(max_centroid_dist_m=1.0)) == []
    # segments that turned by 30° in the scan order the guess does not explain fail the start-index
    # criterion (the others hold: same lengths, centroids, and directions after the guess)
    turned = [replace(s, start_index=s.start_index + int(np.radians(30.0) / step)) for s in seen]
    assert match_segments(segs, turned, pose, step, LineConfig()) == []
    # a shorter view of the first wall (2.4 of 3 m): paired at the default length tolerance,
    # not at a tight one
    cut = extract_segments(_sample_polyline([(-1.0, 2.0), (1.4, 2.0)], 0.01, rng, 0.003))
    assert match_segments(cut, segs, np.zeros(3), step, LineConfig()) == [(0, 0)]
    tight = LineConfig(max_length_diff_m=0.1, max_length_diff_frac=0.1)
    assert match_segments(cut, segs, np.zeros(3), step, tight) == []


def test_a_corridor_leaves_the_segments_unconstrained_and_icp_takes_over():
    walls = np.array([((-20.0, -1.0), (20.0, -1.0)), ((-20.0, 1.0), (20.0, 1.0))])
    rng = np.random.default_rng(7)
    ref = _scan((0.0, 0.0, 0.0), rng, walls)
    cur = _scan((0.0, 0.05, 0.02), rng, walls)
    m = match_lines(ref, cur)
    assert not m.info["segments_constrained"] and m.info["refined"]
    # across the corridor and in yaw the pose is still determined
    assert abs(m.pose[1] - 0.05) < 0.01 and abs(wrap_angle(m.pose[2] - 0.02)) < np.radians(0.3)


def test_too_few_points_do_not_converge():
    rng = np.random.default_rng(8)
    ref = _scan(REF_POSE, rng)
    empty = Scan(0.0, ANGLES, np.full(ANGLES.shape, np.nan))
    m = match_lines(ref, empty)
    assert not m.converged and m.info["segments_cur"] == 0


# ---------------------------------------------------------------- line map

def _wall(p, q, rng, noise=0.003):
    """Segments of one straight wall sampled in the world frame (pose = identity)."""
    return extract_segments(_sample_polyline([p, q], 0.01, rng, noise))


def test_a_reobserved_wall_merges_into_one_extended_segment():
    rng = np.random.default_rng(9)
    lm = LineMap()
    lm.add(_wall((-2.0, 2.0), (1.0, 2.0), rng), (0.0, 0.0, 0.0))
    lm.add(_wall((-0.5, 2.01), (2.5, 2.01), rng), (0.0, 0.0, 0.0))
    assert len(lm) == 1 and lm.merged == 1
    seg = lm.segments[0]
    xs = sorted([seg.start[0], seg.end[0]])
    assert abs(xs[0] + 2.0) < 0.05 and abs(xs[1] - 2.5) < 0.05
    assert abs(seg.centroid[1] - 2.005) < 0.01 and seg.observations == 2


def test_the_same_wall_seen_from_another_pose_merges():
    rng = np.random.default_rng(10)
    pose = np.array([0.5, -0.3, 0.4])
    wall_world = np.array([(-2.0, 2.0), (2.0, 2.0)])
    local = relative(pose, np.array([0.0, 0.0, 0.0]))        # world → scanner frame
    from tofmap.scan2d.scan import transform_points
    p, q = transform_points(local, wall_world)
    lm = LineMap()
    lm.add(_wall((-1.0, 2.0), (2.0, 2.0), rng), (0.0, 0.0, 0.0))
    lm.add(_wall(p, q, rng), pose)
    assert len(lm) == 1


@pytest.mark.parametrize("other", [((-2.0, 2.3), (2.0, 2.3)),      # parallel, 30 cm away
                                   ((3.0, 2.0), (5.0, 2.0)),       # collinear, 1 m gap
                                   ((2.0, 2.0), (2.0, 4.0)),       # perpendicular, touching the end
                                   ((-2.0, 1.8), (2.0, 2.3))])     # crossing at 7°
def test_distinct_walls_stay_apart(other):
    rng = np.random.default_rng(11)
    lm = LineMap()
    lm.add(_wall((-2.0, 2.0), (2.0, 2.0), rng), (0.0, 0.0, 0.0))
    lm.add(_wall(*other, rng), (0.0, 0.0, 0.0))
    assert len(lm) == 2 and lm.merged == 0


def test_map_of_the_room_from_several_poses_lies_on_its_walls():
    rng = np.random.default_rng(12)
    lm = LineMap()
    poses = [(-2.0, -1.0, 0.0), (0.0, 0.0, 1.0), (2.0, -1.5, 2.5), (-1.0, 1.5, -1.0)]
    for pose in poses:
        scan = _scan(pose, rng)
        lm.add(extract_segments(scan.points()), pose)
    assert lm.merged > 0
    walls = ROOM
    for seg in lm.segments:
        # each map segment lies along one room edge (both end points within 3 cm of its line and extent)
        best = np.inf
        for a, b in walls:
            d = (b - a) / np.hypot(*(b - a))
            n = np.array([-d[1], d[0]])
            t = [(e - a) @ d for e in (seg.start, seg.end)]
            inside = min(t) > -0.05 and max(t) < np.hypot(*(b - a)) + 0.05
            if inside:
                best = min(best, max(abs((seg.start - a) @ n), abs((seg.end - a) @ n)))
        assert best < 0.03
    # the long south wall (7 m, seen from every pose) is one segment
    south = [s for s in lm.segments if abs(s.centroid[1] + 2.5) < 0.05 and s.length > 1.0]
    assert len(south) == 1 and south[0].length > 5.0


def test_write_svg(tmp_path):
    rng = np.random.default_rng(13)
    lm = LineMap()
    lm.add(_wall((-2.0, 2.0), (2.0, 2.0), rng), (0.0, 0.0, 0.0))
    lm.add(_wall((-2.0, -1.0), (2.0, -1.0), rng), (0.0, 0.0, 0.0))
    out = tmp_path / "map" / "lines.svg"
    write_svg(out, lm, trajectory=np.array([[0.0, 0.0, 0.0], [1.0, 0.5, 0.1]]))
    root = ET.parse(out).getroot()
    ns = {"s": "http://www.w3.org/2000/svg"}
    lines = root.findall(".//s:g/s:line", ns)
    assert len(lines) == 2
    ys = sorted(float(e.get("y1")) for e in lines)
    # world y up: the wall at y = 2 is drawn above (smaller SVG y than) the wall at y = −1, 3 m × 50 px apart
    assert abs((ys[1] - ys[0]) - 3.0 * 50.0) < 2.0
    top = min(lines, key=lambda e: float(e.get("y1")))
    assert abs(float(top.get("y1")) - 30.0) < 2.0          # the margin: y = 2 m is the map's top
    assert root.find(".//s:polyline", ns) is not None
    assert any(t.text.strip().endswith(" m") for t in root.findall(".//s:text", ns))
    assert list(tmp_path.joinpath("map").iterdir()) == [out]      # no temporary left behind
