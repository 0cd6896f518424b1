"""A global map of line segments (world frame, metres) built from matched scans, and its SVG.

``LineMap.add(segments, pose)`` moves a scan's segments into the world by the scan's pose
(x, y, ψ) and merges each with the map segments it corresponds to, otherwise inserts it.

Correspondence, as in the line-based system: for a map segment P1P2 (length X) and a new
segment Q1Q2 (length Y), with a = |P1Q1|, b = |P2Q1|, c = |P1Q2|, d = |P2Q2|, the cross-distance
conditions a + b < X + T (Q1 lies near P1P2), c + d < X + T (Q2 near P1P2), a + c < Y + T
(P1 near Q1Q2), b + d < Y + T (P2 near Q1Q2) declare a pair when at least two hold. A pair
then corresponds when the lines agree in direction and offset. The study compares slope and
intercept in percent, which is undefined for lines parallel to y and blows up for intercepts
near zero; tofmap compares the normal form instead: the direction difference (modulo π)
within ``max_angle_rad`` and the new segment's end points within ``max_offset_m`` of the
map line.

Merging: each map segment keeps the point count, centroid and scatter of everything merged
into it (a segment of n points and length L stands for n points spread evenly along it), so
the merged line is the total-least-squares line of all its observations; its end points are
the extreme projections of both segments' end points (a re-observed wall extends). A merged
segment is checked again against the rest of the map, so pieces that now overlap join.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tofmap.atomic import atomic_write_text
from tofmap.scan2d.lines import Segment, tls_normal
from tofmap.units import wrap_angle


@dataclass(frozen=True)
class LineMapConfig:
    cross_threshold_m: float = 0.15     # T of the cross-distance conditions
    max_angle_rad: float = np.radians(5.0)
    max_offset_m: float = 0.08


@dataclass
class MapSegment:
    """A world-frame map segment (metres) and the statistics of what was merged into it."""

    start: np.ndarray
    end: np.ndarray
    n_points: float
    centroid: np.ndarray
    scatter: np.ndarray          # 2 × 2, Σ (p − centroid)(p − centroid)ᵀ
    observations: int = 1

    @property
    def length(self) -> float:
        return float(np.hypot(*(self.end - self.start)))

    @property
    def normal(self) -> np.ndarray:
        n, _ = tls_normal(self.scatter[0, 0], self.scatter[0, 1], self.scatter[1, 1], max(self.n_points, 1))
        return n


def _from_segment(seg: Segment, pose) -> MapSegment:
    moved = seg.transformed(pose)
    d = moved.end - moved.start
    u = d / max(moved.length, 1e-12)
    n = max(seg.n_points, 2)
    return MapSegment(start=moved.start, end=moved.end, n_points=float(n), centroid=moved.centroid,
                      scatter=n * moved.length ** 2 / 12.0 * np.outer(u, u))


def _combine(a: MapSegment, b: MapSegment) -> MapSegment:
    n = a.n_points + b.n_points
    c = (a.n_points * a.centroid + b.n_points * b.centroid) / n
    da, db = a.centroid - c, b.centroid - c
    scatter = a.scatter + b.scatter + a.n_points * np.outer(da, da) + b.n_points * np.outer(db, db)
    normal, _ = tls_normal(scatter[0, 0], scatter[0, 1], scatter[1, 1], n)
    direction = np.array([-normal[1], normal[0]])
    ends = np.vstack([a.start, a.end, b.start, b.end])
    t = (ends - c) @ direction
    return MapSegment(start=c + t.min() * direction, end=c + t.max() * direction, n_points=n, centroid=c,
                      scatter=scatter, observations=a.observations + b.observations)


class LineMap:
    """World-frame line segments; ``add`` merges a scan's segments into it."""

    def __init__(self, config: LineMapConfig | None = None):
        self.config = config or LineMapConfig()
        self._segments: list[MapSegment] = []
        # per segment, kept in step with the list for the vectorised correspondence test
        self._geometry = np.zeros((0, 8))   # start (2), end (2), centroid (2), normal (2)
        self.added = 0      # segments inserted as new
        self.merged = 0     # merges performed (a new segment into the map, or two map segments)

    @property
    def segments(self) -> list[MapSegment]:
        return list(self._segments)

    def __len__(self) -> int:
        return len(self._segments)

    def _corresponding(self, seg: MapSegment) -> np.ndarray:
        """Indices of map segments that correspond to ``seg`` (cross distance, direction, offset)."""
        cfg = self.config
        g = self._geometry
        p1, p2, centroids, normals = g[:, 0:2], g[:, 2:4], g[:, 4:6], g[:, 6:8]
        X = np.linalg.norm(p2 - p1, axis=1)
        Y = seg.length
        q1, q2 = seg.start, seg.end
        a = np.linalg.norm(p1 - q1, axis=1)
        b = np.linalg.norm(p2 - q1, axis=1)
        c = np.linalg.norm(p1 - q2, axis=1)
        d = np.linalg.norm(p2 - q2, axis=1)
        T = cfg.cross_threshold_m
        votes = (a + b < X + T).astype(int) + (c + d < X + T) + (a + c < Y + T) + (b + d < Y + T)
        n_new = seg.normal
        angle = np.abs(wrap_angle(2 * (np.arctan2(normals[:, 1], normals[:, 0]) - np.arctan2(n_new[1], n_new[0])))) / 2
        offset = np.maximum(np.abs(np.einsum("ij,ij->i", q1 - centroids, normals)),
                            np.abs(np.einsum("ij,ij->i", q2 - centroids, normals)))
        return np.flatnonzero((votes >= 2) & (angle <= cfg.max_angle_rad) & (offset <= cfg.max_offset_m))

    def _insert(self, seg: MapSegment) -> None:
        """Merge ``seg`` with every corresponding map segment (repeatedly, as it grows), or add it."""
        hits = self._corresponding(seg)
        if len(hits) == 0:
            self.added += 1
        while len(hits):
            for k in sorted(hits.tolist(), reverse=True):
                seg = _combine(self._segments.pop(k), seg)
                self.merged += 1
            self._geometry = np.delete(self._geometry, hits, axis=0)
            hits = self._corresponding(seg)
        self._segments.append(seg)
        self._geometry = np.vstack([self._geometry, np.concatenate([seg.start, seg.end, seg.centroid, seg.normal])])

    def add(self, segments: list[Segment], pose) -> None:
        """Merge a scan's segments (scanner frame) taken at world pose (x, y, ψ) into the map."""
        pose = np.asarray(pose, dtype=float)
        for seg in segments:
            if seg.length > 0:
                self._insert(_from_segment(seg, pose))


def _nice_length(span: float) -> float:
    """A 1-2-5 length near a fifth of ``span`` (m) for the scale bar."""
    target = max(span / 5.0, 1e-3)
    exp = np.floor(np.log10(target))
    for m in (5.0, 2.0, 1.0):
        if m * 10 ** exp <= target:
            return float(m * 10 ** exp)
    return float(10 ** exp)


def write_svg(path, line_map: LineMap, trajectory: np.ndarray | None = None, pixels_per_m: float = 50.0,
              margin_px: float = 30.0) -> None:
    """The map's segments (black) and, if given, the trajectory ((N, ≥2) world x, y in metres,
    red) as SVG; world y points up; a scale bar in metres. Written atomically."""
    segs = line_map.segments
    pts = [np.array([s.start, s.end]) for s in segs]
    if trajectory is not None and len(trajectory):
        pts.append(np.asarray(trajectory, dtype=float)[:, :2])
    allp = np.vstack(pts) if pts else np.zeros((1, 2))
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    span = np.maximum(hi - lo, 1.0)
    bar = _nice_length(float(span[0]))
    width = span[0] * pixels_per_m + 2 * margin_px
    height = span[1] * pixels_per_m + 2 * margin_px + 30.0

    def xy(p):
        return (p[..., 0] - lo[0]) * pixels_per_m + margin_px, (hi[1] - p[..., 1]) * pixels_per_m + margin_px

    lines = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{width:.0f}" height="{height:.0f}" '
             f'viewBox="0 0 {width:.1f} {height:.1f}">',
             f'<title>tofmap line map: {len(segs)} segments (1 m = {pixels_per_m:g} px, y up)</title>',
             '<rect width="100%" height="100%" fill="white"/>',
             '<g stroke="black" stroke-width="2" stroke-linecap="round">']
    for s in segs:
        (x0, x1), (y0, y1) = xy(np.array([s.start, s.end]))
        lines.append(f'<line x1="{x0:.1f}" y1="{y0:.1f}" x2="{x1:.1f}" y2="{y1:.1f}"/>')
    lines.append("</g>")
    if trajectory is not None and len(trajectory):
        tx, ty = xy(np.asarray(trajectory, dtype=float)[:, :2])
        coords = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(tx, ty))
        lines.append(f'<polyline points="{coords}" fill="none" stroke="red" stroke-width="1"/>')
    y_bar = height - 20.0
    x_end = margin_px + bar * pixels_per_m
    lines += [f'<line x1="{margin_px:.1f}" y1="{y_bar:.1f}" x2="{x_end:.1f}" y2="{y_bar:.1f}" '
              'stroke="black" stroke-width="3"/>',
              f'<text x="{x_end + 6:.1f}" y="{y_bar + 4:.1f}" font-family="sans-serif" font-size="12">'
              f'{bar:g} m</text>', "</svg>"]
    atomic_write_text(path, "\n".join(lines) + "\n")
