"""Polar scan matching (PSM): the current scan's pose in the reference scan's frame.

As the quadcopter PSM study (after Diosi & Kleeman) describes it:

1. median filter on the ranges (``median_window`` beams); segmentation into regions
   wherever consecutive ranges jump by more than ``max_diff_m`` (or a beam is empty);
2. projection of the current scan into the reference frame with the pose estimate
   (x, y, ψ): r′ = √((r cos(ξ+ψ)+x)² + (r sin(ξ+ψ)+y)²), ξ′ = atan2(…, …); the
   projected points are interpolated, within a region, onto the reference bearings
   (consecutive points whose ξ′ decreases face away from the reference and are not
   used; where several surfaces cover a bearing the nearest one is kept);
3. translation by weighted least squares, Δ = (HᵀWH)⁻¹HᵀW(r_ref − r′), H_i = ∂r′_i/∂(x, y)
   = (cos ξ_i, sin ξ_i), weights w_i = 1/(d_i² + ε) with d_i the range residual;
4. orientation by shifting the projected scan ±``search_rad`` in ``search_step_rad``
   steps, taking the mean absolute range error at each shift and the vertex of the
   parabola through the best shift and its two neighbours (each error capped at
   ``max_residual_m`` by default, ``truncate_orientation``: without the cap a surface
   seen in one scan only dominates the mean and the orientation and translation
   steps can cycle; on the first 150 Intel pairs with a 10 cm / 5° prior the cap cut
   the failures (> 20 cm) from 13 % to 3 %); the shift turns the
   projected scan about the reference origin, so ψ and (x, y) are both updated;
5. alternating 4 and 3 until the translation step |dx| + |dy| < ``tolerance_m`` or
   ``max_iterations``;
6. (tofmap's addition, ``fine_orientation``) after convergence ψ is polished in brackets
   of ¼ and 1/16 of the search step and one more translation step is taken: the
   study's 1° parabola is biased on the V-shaped error (a few hundredths of a degree per
   pair, which a trajectory accumulates).

Both scans must have evenly spaced bearings (a laser scanner's, or a binned ToF cut).
Units: metres, radians; poses (x, y, ψ) as in tofmap.scan2d.scan.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from tofmap.scan2d.scan import Match, Scan
from tofmap.units import wrap_angle


@dataclass(frozen=True)
class PSMConfig:
    """PSM parameters (metres, radians)."""

    median_window: int = 5            # beams, odd; 1 = off
    max_diff_m: float = 0.15          # Max_diff: a larger jump between neighbours starts a new region
    epsilon_m2: float = 0.01          # ε in w = 1/(d² + ε), m²
    max_residual_m: float = 1.0       # range residuals above this are not used in the translation step
    truncate_orientation: bool = True   # cap each |error| of the shift search at max_residual_m
    search_rad: float = np.radians(20.0)
    search_step_rad: float = np.radians(1.0)
    tolerance_m: float = 0.01         # stop when |dx| + |dy| of a translation step is below this
    max_iterations: int = 30
    fine_orientation: bool = True     # after convergence: ψ polished in ¼ and 1/16 step brackets, one more translation step
    min_matched: int = 20             # fewer matched bearings than this: the match has failed
    coarse: bool = False              # coarse initial search (tofmap.scan2d.coarse) before matching
    coarse_refine: int = 2            # best coarse candidates (the initial guess competing) refined


@dataclass
class PolarScan:
    """A scan prepared for PSM: filtered ranges (NaN = nothing), bearings, and what every
    projection of it and every match against it reuse."""

    ranges: np.ndarray          # (n,) filtered ranges, m
    angles: np.ndarray          # (n,) bearings, rad
    joined: np.ndarray          # (n − 1,) beams j and j + 1 are returns of one region
    angle_min: float
    angle_step: float
    xy: np.ndarray              # (2, n) the filtered returns as points, scanner frame (m); (0, 0) where empty
    bearing_cs: np.ndarray      # (2, n) cos and sin of the bearings (the translation step's H)
    grid: np.ndarray            # (n,) angle_min + k·angle_step, the bearings projections are resampled at

    @property
    def valid(self) -> np.ndarray:
        return np.isfinite(self.ranges)


def median_filter(ranges: np.ndarray, window: int) -> np.ndarray:
    """Running median over ``window`` (odd) beams, ignoring empty beams; empty beams stay empty."""
    if window <= 1:
        return ranges.copy()
    half = window // 2
    n = len(ranges)
    padded = np.concatenate([np.full(half, np.nan), ranges, np.full(half, np.nan)])
    # windows without an empty beam: sorted by an odd-even transposition network of
    # element-wise min/max over the shifted copies (exact: it only moves values)
    rows = [padded[i:i + n] for i in range(window)]
    for rnd in range(window):
        for i in range(rnd % 2, window - 1, 2):
            rows[i], rows[i + 1] = np.minimum(rows[i], rows[i + 1]), np.maximum(rows[i], rows[i + 1])
    out = 0.5 * (rows[(window - 1) // 2] + rows[window // 2])
    finite = np.concatenate([[0], np.cumsum(np.isfinite(padded))])
    count = finite[window:] - finite[:-window]
    partial = np.flatnonzero((count < window) & np.isfinite(ranges))
    if len(partial):
        # windows with empty beams: sort puts NaN last, the median of the finite values
        s = np.sort(padded[partial[:, None] + np.arange(window)], axis=1)
        count, rows = count[partial], np.arange(len(partial))
        out[partial] = 0.5 * (s[rows, (count - 1) // 2] + s[rows, count // 2])
    out[~np.isfinite(ranges)] = np.nan
    return out


def segment_regions(ranges: np.ndarray, max_diff_m: float) -> np.ndarray:
    """Region label per beam: a new region starts where the range jumps by more than
    ``max_diff_m`` from the previous beam or either beam is empty."""
    d = np.abs(np.diff(ranges))
    breaks = ~(d <= max_diff_m)              # NaN (an empty beam) breaks too
    return np.concatenate([[0], np.cumsum(breaks)])


def bearing_step(angles: np.ndarray) -> float:
    """The bearing step (rad) of a scan PSM can match; ValueError unless there are at least
    3 evenly spaced, increasing bearings."""
    if len(angles) < 3:
        raise ValueError(f"PSM needs scans of at least 3 beams, this one has {len(angles)}")
    step = (angles[-1] - angles[0]) / (len(angles) - 1)
    if not step > 0 or np.max(np.abs(np.diff(angles) - step)) > 1e-6 + 1e-3 * abs(step):
        raise ValueError("PSM needs evenly spaced, increasing bearings")
    return float(step)


def prepare(scan: Scan, config: PSMConfig) -> PolarScan:
    """Median filter and segmentation; checks that the bearings are evenly spaced."""
    a = np.asarray(scan.angles, dtype=float)
    step = bearing_step(a)
    r = median_filter(np.where(scan.valid, scan.ranges, np.nan).astype(float), config.median_window)
    region = segment_regions(r, config.max_diff_m)
    cs = np.array([np.cos(a), np.sin(a)])
    return PolarScan(r, a, region[:-1] == region[1:], float(a[0]), float(step), cs * np.nan_to_num(r, nan=0.0),
                     cs, float(a[0]) + np.arange(len(a)) * float(step))


def project(current: PolarScan, pose, reference: PolarScan) -> np.ndarray:
    """The current scan seen from the reference origin, at the reference bearings:
    ranges (n_ref,), +inf where no region of the current scan covers the bearing."""
    x, y, psi = pose
    c, s = np.cos(psi), np.sin(psi)
    qx, qy = current.xy
    px = c * qx - s * qy + x                # = r cos(ξ + ψ) + x
    py = s * qx + c * qy + y                # = r sin(ξ + ψ) + y
    ap = np.arctan2(py, px)                 # ξ′
    px *= px
    py *= py
    rp = np.sqrt(np.add(px, py, out=px), out=px)   # r′
    a_lo, r_lo = ap[:-1], rp[:-1]
    span = ap[1:] - a_lo
    # beam pairs of one region whose ξ′ increases (a decreasing pair faces away from the reference)
    forward = span > 0
    forward &= span < np.pi
    forward &= current.joined
    # pair j covers the reference bearings ceil(u_j) … floor(u_j+1), u = (ξ′ − a0) / Δa
    n = len(reference.ranges)
    u = ap - reference.angle_min
    u /= reference.angle_step
    lo = np.maximum(np.ceil(u[:-1]), 0)
    covered = np.minimum(np.floor(u[1:]), n - 1)
    covered -= lo
    covered += 1
    covered *= forward
    counts = np.maximum(covered, 0).astype(np.int64)
    out = np.full(n, np.inf)
    total = int(counts.sum())
    if total:
        slope = np.subtract(rp[1:], r_lo)
        np.divide(slope, span, out=slope, where=forward)                  # dr/dξ along each pair
        pair = np.repeat(np.arange(len(counts)), counts)
        first = lo.astype(np.int64) + counts - np.cumsum(counts)          # bearing index − running index
        k = first[pair]
        k += np.arange(total)
        r = reference.grid[k]
        r -= a_lo[pair]
        r *= slope[pair]
        r += r_lo[pair]
        np.minimum.at(out, k, r)
    return out


class ShiftSearch:
    """The orientation step against one reference scan: rotation δ (rad) about the reference
    origin that best overlays a projected scan on the reference: mean absolute error over
    shifts ±search in steps, parabola vertex. Its buffers are allocated once per reference."""

    def __init__(self, reference: PolarScan, config: PSMConfig):
        da = reference.angle_step
        self.config, self.angle_step = config, da
        self.step = max(1, int(round(config.search_step_rad / da)))
        half = int(round(config.search_rad / (self.step * da)))
        self.shifts = np.arange(-half, half + 1)
        self.n = n = len(reference.ranges)
        self.pad = half * self.step
        self.padded = np.full(n + 2 * self.pad, np.inf)
        # row s is the projection shifted by shifts[s] steps: a strided view of the padded buffer
        self.shifted = self._rows(self.padded)
        self.diff = np.empty(self.shifted.shape)
        valid = reference.valid
        self.ranges_low = np.where(valid, reference.ranges, -np.inf)   # −inf: |projected − it| = inf
        # overlap[s, j] = 1 where projected bearing j meets a reference return at shift s, so
        # overlap @ (projected valid) counts the matched bearings per shift (exact: small integers)
        none = np.zeros(self.pad, np.float32)
        self.overlap = np.ascontiguousarray(self._rows(np.concatenate([none, valid.astype(np.float32), none]))[::-1])
        self.projected_valid = np.empty(n, np.float32)

    def _rows(self, padded: np.ndarray) -> np.ndarray:
        """Read-only view (shifts, n): row s = padded[s·step : s·step + n]."""
        item = padded.itemsize
        return np.lib.stride_tricks.as_strided(padded, (len(self.shifts), self.n), (self.step * item, item),
                                               writeable=False)

    def __call__(self, projected: np.ndarray) -> float:
        cfg, n = self.config, self.n
        self.padded[self.pad:self.pad + n] = projected
        d = np.subtract(self.shifted, self.ranges_low, out=self.diff)     # +inf where either is empty
        np.isfinite(projected, out=self.projected_valid)
        count = (self.overlap @ self.projected_valid).astype(np.int64)
        np.abs(d, out=d)
        if cfg.truncate_orientation:
            # each empty pair adds exactly max_residual_m: take those out again
            np.minimum(d, cfg.max_residual_m, out=d)
            total = d.sum(axis=1) - cfg.max_residual_m * (n - count)
        else:
            d[d == np.inf] = 0.0
            total = d.sum(axis=1)
        err = np.where(count >= cfg.min_matched, total / np.maximum(count, 1), np.inf)
        m = int(np.argmin(err))
        if not np.isfinite(err[m]):
            return 0.0
        offset = 0.0
        if 0 < m < len(err) - 1 and np.isfinite(err[m - 1]) and np.isfinite(err[m + 1]):
            a = err[m - 1] - 2 * err[m] + err[m + 1]
            if a > 0:
                offset = 0.5 * (err[m - 1] - err[m + 1]) / a
        # projected[i + s] matches reference[i]: the projection sits s steps counter-clockwise too far
        return -float(self.shifts[m] + offset) * self.step * self.angle_step


def translation_step(reference: PolarScan, projected: np.ndarray, config: PSMConfig) -> np.ndarray | None:
    """Weighted least-squares translation (dx, dy) (m) of the projected scan; None when
    too few bearings match or the geometry leaves it undetermined."""
    e = reference.ranges - projected
    ok = np.abs(e) < config.max_residual_m                # False where either is empty (NaN, inf)
    e = e[ok]
    if len(e) < config.min_matched:
        return None
    H = np.compress(ok, reference.bearing_cs, axis=1)     # rows cos ξ_i, sin ξ_i
    wH = H * (1.0 / (e * e + config.epsilon_m2))
    (a00, a01), (a10, a11) = wH @ H.T
    b0, b1 = wH @ e
    det = a00 * a11 - a01 * a10
    if det <= 1e-12 * (a00 + a11) ** 2:
        return None
    return np.array([(a11 * b0 - a01 * b1) / det, (a00 * b1 - a10 * b0) / det])


def range_residuals(reference: PolarScan, projected: np.ndarray, config: PSMConfig) -> tuple[float, int, float]:
    """RMS range residual (m) over bearings that match within ``max_residual_m``, their
    number, and the mean residual truncated at ``max_residual_m`` over every reference
    return (an empty projection counts the full amount): the score candidates compete on."""
    e = np.abs(reference.ranges - projected)
    ref_ok = reference.valid
    ok = np.isfinite(e) & (e < config.max_residual_m)
    rms = float(np.sqrt(np.mean(e[ok] ** 2))) if ok.any() else float("nan")
    truncated = np.where(ok, e, config.max_residual_m)[ref_ok]
    return rms, int(ok.sum()), float(truncated.mean()) if len(truncated) else float("inf")


def _mean_abs_error(reference: PolarScan, projected: np.ndarray, config: PSMConfig) -> float:
    e = np.abs(reference.ranges - projected)
    e = e[np.isfinite(e)]
    if config.truncate_orientation:
        e = np.minimum(e, config.max_residual_m)
    return float(e.mean()) if len(e) >= config.min_matched else np.inf


def fine_orientation(ref: PolarScan, cur: PolarScan, pose: np.ndarray, config: PSMConfig) -> np.ndarray:
    """Polish ψ with brackets of ¼ and 1/16 of the search step: the mean absolute error at
    ±h (the current scan re-projected, turned about the reference origin) and the parabola
    vertex, clipped to the bracket. The error is V-shaped with unequal slopes near its
    minimum, so a parabola through 1° samples misplaces the vertex by a few hundredths of
    a degree; the narrower brackets shrink that bias with them."""
    for h in (config.search_step_rad / 4, config.search_step_rad / 16):
        e = [_mean_abs_error(ref, project(cur, _rotate_about_origin(pose, d), ref), config) for d in (-h, 0.0, h)]
        if not np.all(np.isfinite(e)):
            break
        a = e[0] - 2 * e[1] + e[2]
        d = 0.5 * (e[0] - e[2]) / a * h if a > 0 else (h if e[2] < e[0] else -h)
        pose = _rotate_about_origin(pose, float(np.clip(d, -h, h)))
    return pose


def _rotate_about_origin(pose: np.ndarray, delta: float) -> np.ndarray:
    c, s = math.cos(delta), math.sin(delta)
    return np.array([c * pose[0] - s * pose[1], s * pose[0] + c * pose[1], pose[2] + delta])


def _match_prepared(ref: PolarScan, cur: PolarScan, initial, config: PSMConfig,
                    orientation_step: ShiftSearch) -> tuple[np.ndarray, int, bool]:
    pose = np.asarray(initial, dtype=float).copy()
    converged = False
    it = 0
    for it in range(1, config.max_iterations + 1):
        pose = _rotate_about_origin(pose, orientation_step(project(cur, pose, ref)))
        delta = translation_step(ref, project(cur, pose, ref), config)
        if delta is None:
            break
        pose[:2] += delta
        if abs(delta[0]) + abs(delta[1]) < config.tolerance_m:
            converged = True
            break
    if converged and config.fine_orientation:
        pose = fine_orientation(ref, cur, pose, config)
        delta = translation_step(ref, project(cur, pose, ref), config)
        if delta is not None:
            pose[:2] += delta
    pose[2] = wrap_angle(pose[2])
    return pose, it, converged


def match_psm(reference: Scan, current: Scan, initial=(0.0, 0.0, 0.0), config: PSMConfig | None = None) -> Match:
    """Pose (x, y, ψ) of ``current`` in ``reference``'s frame by polar scan matching,
    starting from ``initial``. With ``config.coarse`` the start comes from the coarse
    search (tofmap.scan2d.coarse): its ``coarse_refine`` best candidates, ``initial``
    competing with them, are refined and the one that overlays the points best
    (``coarse.overlay_scores``) is kept."""
    cfg = config or PSMConfig()
    started = time.perf_counter()
    ref, cur = prepare(reference, cfg), prepare(current, cfg)
    starts = [np.asarray(initial, dtype=float)]
    if cfg.coarse:
        from tofmap.scan2d.coarse import coarse_candidates

        starts = coarse_candidates(reference, current, also=starts)[:cfg.coarse_refine]
    orientation_step = ShiftSearch(ref, cfg)
    results = [_match_prepared(ref, cur, start, cfg, orientation_step) for start in starts]
    best = 0
    if len(results) > 1:
        from tofmap.scan2d.coarse import overlay_scores

        # several starts: the result that overlays the points best wins (range errors alone
        # cannot tell a corridor's true match from one slid along it)
        best = int(np.argmin(overlay_scores(reference, current, [pose for pose, _, _ in results])))
    pose, iterations, converged = results[best]
    rms, matched, truncated = range_residuals(ref, project(cur, pose, ref), cfg)
    converged = converged and matched >= cfg.min_matched
    return Match(pose=pose, iterations=iterations if not cfg.coarse else sum(r[1] for r in results),
                 time_s=time.perf_counter() - started, residual_m=rms, converged=converged,
                 info={"matched": matched, "truncated_error_m": truncated, "starts": len(starts)})
