"""Frame preparation for registration: range and confidence filtering, KNN denoising,
normals, voxel downsampling. Everything in the camera frame C, metres.

Organised frames larger than the pipeline needs are thinned first by a pixel stride
(every s-th row and column): registration uses 5,000 source points and a 5 cm voxel
cloud, the map 2 cm voxels, and every pixel-window parameter here (KNN window, edge
test, grid normals) was set for the Pico Flexx's 224 × 171 = 38,304 pixels — so a
frame keeps at most ``max_pixels`` (that count) pixels: a 640 × 480 Kinect frame is
read at stride 3 (213 × 160; a pixel then spans 5.8 mm per metre of range, finer than
both voxel sizes up to 3.4 m).

KNN denoising is the study's: a point is removed when it has fewer than k neighbours
within T metres. On organised frames the neighbours are searched in the pixel window
around each point (vectorised over the image; a ToF pixel's 3-D neighbours within
T are its image neighbours: at 4 m a Pico Flexx pixel spans 2 cm, so T = 0.1 m is
within ±5 pixels), on unorganised clouds with a KD-tree (scipy cKDTree, k-th
neighbour distance ≤ T).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from tofmap.read.frames import Frame


@dataclass
class FramePrepConfig:
    """Settings of ``prepare_frame`` (metres; confidence in [0, 1])."""

    #: organised frames with more pixels are thinned by an integer pixel stride to at most this
    #: many (the Pico Flexx's 224 × 171; see the module docstring)
    max_pixels: int = 224 * 171
    min_range_m: float = 0.1
    max_range_m: float = 4.0
    min_confidence: float = 0.05
    knn_k: int = 3                 # neighbours needed within knn_radius_m to keep a point
    knn_radius_m: float = 0.1
    knn_window_px: int = 5         # half-width of the pixel window searched on organised frames
    #: flying pixels (organised frames): a pixel whose range differs from a 4-neighbour's by
    #: more than edge_jump_m + edge_jump_rel · range sits on a depth edge and is removed (0: off)
    edge_jump_m: float = 0.03
    edge_jump_rel: float = 0.03
    voxel_m: float = 0.05          # voxel downsampling of the cloud that maps are built from
    #: ICP's source points: a random subsample of the kept raw points (voxel centroids would
    #: bias the fit by several mm: they do not sit on the same surface spot from frame to frame);
    #: 2,500 halve ICP's time against 5,000 at the simulations' ATE within ±3 mm (TUM fr1_xyz's
    #: method 4: 2.38 → 2.45 cm; 1,500: 2.81 cm)
    source_points: int = 2500
    #: frame k's subsample is drawn with the seed k + source_seed: runs repeat exactly, and
    #: another value shows how much a result owes to the draw (TUM fr1_xyz's ATE moves by
    #: ±1–2 mm: docs/registration_benchmark.md)
    source_seed: int = 0
    normal_radius_m: float = 0.15
    normal_max_nn: int = 20
    #: False: the kept points only (``xyz``, all a map needs), without the normals, the
    #: voxel cloud and ICP's source subsample (empty clouds); organised frames only
    clouds: bool = True


@dataclass
class PreparedFrame:
    """A frame ready for registration and mapping (camera frame, metres): ``xyz`` the
    kept points — organised (H, W, 3) with NaN where removed, or (N, 1, 3) —,
    ``cloud`` the voxel-downsampled open3d cloud with normals (for local maps) and
    ``source`` the subsample ICP registers; counts of removed points per reason;
    ``amplitude`` the frame's gray values (sensor units) beside ``xyz`` — (H, W) or
    (N, 1) — or None."""

    index: int
    t: float
    xyz: np.ndarray
    cloud: o3d.geometry.PointCloud
    source: o3d.geometry.PointCloud
    removed: dict[str, int]
    organised: bool = True
    amplitude: np.ndarray | None = None

    @property
    def points(self) -> np.ndarray:
        """(M, 3) kept points."""
        flat = self.xyz.reshape(-1, 3)
        return flat[np.isfinite(flat[:, 2])]

    @property
    def point_amplitude(self) -> np.ndarray | None:
        """(M,) amplitude of each of ``points`` (sensor units), or None."""
        if self.amplitude is None:
            return None
        return self.amplitude.reshape(-1)[np.isfinite(self.xyz.reshape(-1, 3)[:, 2])]

    def __getstate__(self) -> dict:
        """Picklable (to come from a worker process): open3d's clouds as arrays."""
        state = dict(self.__dict__)
        state["cloud"] = (np.asarray(self.cloud.points), np.asarray(self.cloud.normals))
        state["source"] = np.asarray(self.source.points)
        return state

    def __setstate__(self, state: dict) -> None:
        points, normals = state["cloud"]
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        if len(normals):
            cloud.normals = o3d.utility.Vector3dVector(normals)
        state = dict(state, cloud=cloud, source=o3d.geometry.PointCloud(o3d.utility.Vector3dVector(state["source"])))
        self.__dict__.update(state)


def pixel_range(xyz: np.ndarray) -> np.ndarray:
    """(H, W) range (m) of each pixel of an organised frame, NaN where it is."""
    x, y, z = (xyz[..., j] for j in range(3))
    return np.sqrt(x * x + y * y + z * z)


def range_confidence_mask(frame: Frame, cfg: FramePrepConfig,
                          rng: np.ndarray | None = None) -> tuple[np.ndarray, dict[str, int]]:
    """Valid pixels inside the range limits and above the confidence threshold
    (``rng``: the frame's ``pixel_range`` where already known)."""
    valid = frame.valid
    rng = pixel_range(frame.xyz) if rng is None else rng
    in_range = (rng >= cfg.min_range_m) & (rng <= cfg.max_range_m)  # NaN compares False
    keep = valid & in_range
    removed = {"invalid": int((~valid).sum()), "range": int((valid & ~in_range).sum())}
    if frame.confidence is not None and cfg.min_confidence > 0:
        conf_ok = frame.confidence >= cfg.min_confidence
        removed["confidence"] = int((keep & ~conf_ok).sum())
        keep &= conf_ok
    return keep, removed


def depth_edge_mask(xyz: np.ndarray, jump_m: float, jump_rel: float, rng: np.ndarray | None = None) -> np.ndarray:
    """(H, W) True where a pixel's range differs from one of its 4-neighbours' by more
    than jump_m + jump_rel · range: mixed foreground/background returns (flying pixels).
    ``rng``: the frame's ``pixel_range`` where already known."""
    r = pixel_range(xyz) if rng is None else rng
    jump = np.zeros(r.shape, dtype=np.float32)
    for a, b in ((np.s_[:, 1:], np.s_[:, :-1]), (np.s_[1:, :], np.s_[:-1, :])):
        d = np.abs(r[a] - r[b])
        d = np.where(np.isfinite(d), d, 0.0)
        jump[a] = np.maximum(jump[a], d)
        jump[b] = np.maximum(jump[b], d)
    return jump > jump_m + jump_rel * np.nan_to_num(r)


def knn_denoise_organised(xyz: np.ndarray, keep: np.ndarray, k: int, radius: float, window: int) -> np.ndarray:
    """Pixels of ``keep`` that have at least ``k`` kept neighbours within ``radius`` (m)
    inside the (2·window + 1)² pixel window. Rings of pixels are searched outward: the
    first ring over the whole image (each pixel pair once, by shifted image planes), the
    next ones only for the pixels still short of k neighbours (usually few)."""
    h, w = keep.shape
    pad = np.full((3, h + 2 * window, w + 2 * window), np.nan, dtype=np.float32)
    inner = np.s_[window:window + h, window:window + w]
    for j in range(3):
        pad[j][inner] = np.where(keep, xyz[..., j], np.nan)
    r2 = np.float32(radius * radius)
    count = np.zeros((h + 2 * window, w + 2 * window), dtype=np.int32)
    # ring 1: the pair (p, p + o) for the 4 offsets o of one half-ring counts for both pixels
    for dy, dx in ((0, 1), (1, -1), (1, 0), (1, 1)):
        a = np.s_[window:window + h, window:window + w]
        b = np.s_[window + dy:window + dy + h, window + dx:window + dx + w]
        d2 = (pad[0][b] - pad[0][a]) ** 2
        d2 += (pad[1][b] - pad[1][a]) ** 2
        d2 += (pad[2][b] - pad[2][a]) ** 2
        near = d2 <= r2  # NaN compares False
        count[a] += near
        count[b] += near
    count = count[inner]
    rows, cols = np.nonzero(keep & (count < k))
    todo_count = count[rows, cols]
    centre = pad[:, rows + window, cols + window]
    for ring in range(2, window + 1):
        if not len(rows):
            break
        offsets = [(dy, dx) for dy in range(-ring, ring + 1) for dx in range(-ring, ring + 1)
                   if max(abs(dy), abs(dx)) == ring]
        r, c = rows + window, cols + window
        for dy, dx in offsets:
            d2 = (pad[0, r + dy, c + dx] - centre[0]) ** 2
            d2 += (pad[1, r + dy, c + dx] - centre[1]) ** 2
            d2 += (pad[2, r + dy, c + dx] - centre[2]) ** 2
            todo_count += d2 <= r2
        count[rows, cols] = todo_count
        short = todo_count < k
        rows, cols, todo_count, centre = rows[short], cols[short], todo_count[short], centre[:, short]
    return keep & (count >= k)


def knn_denoise_points(points: np.ndarray, k: int, radius: float) -> np.ndarray:
    """Mask of points with at least ``k`` other points within ``radius`` (m): KD-tree."""
    if len(points) <= k:
        return np.zeros(len(points), dtype=bool)
    d, _ = cKDTree(points).query(points, k=k + 1, distance_upper_bound=radius, workers=-1)
    return np.isfinite(d[:, k])


def organised_normals(xyz: np.ndarray) -> np.ndarray:
    """Per-pixel unit normals (H, W, 3) from central differences on the image grid,
    oriented toward the camera (NaN where a neighbour is missing)."""
    x, y, z = (xyz[..., j] for j in range(3))
    n = np.full(xyz.shape, np.nan, dtype=np.result_type(xyz.dtype, np.float32))
    c = np.s_[1:-1, 1:-1]
    ax, ay, az = (q[1:-1, 2:] - q[1:-1, :-2] for q in (x, y, z))   # along the row
    bx, by, bz = (q[2:, 1:-1] - q[:-2, 1:-1] for q in (x, y, z))   # down the column
    nx, ny, nz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    norm = np.sqrt(nx * nx + ny * ny + nz * nz)
    # the camera is at the origin: normals face it
    sign = np.where(nx * x[c] + ny * y[c] + nz * z[c] > 0, -1.0, 1.0).astype(n.dtype) / norm
    n[c + (0,)], n[c + (1,)], n[c + (2,)] = nx * sign, ny * sign, nz * sign
    return n


def pixel_stride(shape: tuple[int, int], max_pixels: int) -> int:
    """The smallest integer stride s with ceil(H/s)·ceil(W/s) ≤ ``max_pixels``."""
    h, w = shape
    s = max(1, math.ceil(math.sqrt(h * w / max_pixels)))
    while math.ceil(h / s) * math.ceil(w / s) > max_pixels:
        s += 1
    return s


def thinned(frame: Frame, stride: int) -> Frame:
    """Every ``stride``-th row and column of an organised frame."""
    if stride == 1:
        return frame
    cut = np.s_[::stride, ::stride]
    return Frame(frame.index, frame.t, frame.xyz[cut], None if frame.confidence is None else frame.confidence[cut],
                 None if frame.amplitude is None else frame.amplitude[cut], frame.organised)


def prepare_frame(frame: Frame, cfg: FramePrepConfig) -> PreparedFrame:
    """Thin (large organised frames), filter, denoise, downsample and attach normals."""
    if frame.organised:
        stride = pixel_stride(frame.shape, cfg.max_pixels)
        native = frame.shape[0] * frame.shape[1]
        frame = thinned(frame, stride)
        rng = pixel_range(frame.xyz)
        keep, removed = range_confidence_mask(frame, cfg, rng)
        if stride > 1:
            removed["pixel stride"] = native - frame.shape[0] * frame.shape[1]
        if cfg.edge_jump_m > 0:
            edge = keep & depth_edge_mask(frame.xyz, cfg.edge_jump_m, cfg.edge_jump_rel, rng)
            removed["depth edge"] = int(edge.sum())
            keep &= ~edge
        kept = knn_denoise_organised(frame.xyz, keep, cfg.knn_k, cfg.knn_radius_m, cfg.knn_window_px)
        removed["knn"] = int((keep & ~kept).sum())
        xyz = np.where(kept[..., None], frame.xyz, np.nan).astype(np.float32)
        amplitude = None if frame.amplitude is None else np.asarray(frame.amplitude, dtype=np.float32)
        if not cfg.clouds:
            return PreparedFrame(frame.index, frame.t, xyz, o3d.geometry.PointCloud(), o3d.geometry.PointCloud(),
                                 removed, True, amplitude)
        normals = organised_normals(frame.xyz)
        good_n = kept & np.isfinite(normals).all(axis=-1)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(frame.xyz[good_n].astype(np.float64)))
        cloud.normals = o3d.utility.Vector3dVector(normals[good_n].astype(np.float64))
        cloud = cloud.voxel_down_sample(cfg.voxel_m)
        cloud.normalize_normals()
    else:
        pts = frame.points()
        amplitude = None if frame.amplitude is None else \
            np.asarray(frame.amplitude, dtype=np.float32).reshape(frame.shape)[frame.valid]
        rng = np.linalg.norm(pts, axis=1)
        in_range = (rng >= cfg.min_range_m) & (rng <= cfg.max_range_m)
        removed = {"range": int((~in_range).sum())}
        pts = pts[in_range]
        ok = knn_denoise_points(pts, cfg.knn_k, cfg.knn_radius_m)
        removed["knn"] = int((~ok).sum())
        pts = pts[ok]
        if amplitude is not None:
            amplitude = amplitude[in_range][ok][:, None]
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts)).voxel_down_sample(cfg.voxel_m)
        if len(cloud.points):  # none may be left
            cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(cfg.normal_radius_m, cfg.normal_max_nn))
            cloud.orient_normals_towards_camera_location(np.zeros(3))
        xyz = pts.astype(np.float32)[:, None, :]
    flat = xyz.reshape(-1, 3)
    kept_pts = flat[np.isfinite(flat[:, 2])].astype(np.float64)
    if len(kept_pts) > cfg.source_points:
        pick = np.random.default_rng(frame.index + cfg.source_seed).choice(len(kept_pts), cfg.source_points,
                                                                           replace=False)
        kept_pts = kept_pts[np.sort(pick)]
    source = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(kept_pts))
    return PreparedFrame(frame.index, frame.t, xyz, cloud, source, removed, frame.organised, amplitude)
