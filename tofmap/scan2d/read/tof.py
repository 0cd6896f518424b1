"""A planar scan cut from each ToF frame of a tofmap recording.

Each frame's points go from the camera frame into the body frame (T_body_camera),
then into a level virtual frame V by the navigation's roll φ and pitch θ at the
frame's time: p_V = T·p_B with T = T_y(θ)·T_x(φ) = Ry(θ)·Rx(φ) (the body's
R_WB = Rz(ψ)·Ry(θ)·Rx(φ) without its yaw; scipy Rotation, applied to every point).
The points of a horizontal band |z_V − h| ≤ ``band_m`` around the camera's height h
are converted to polar (r, ξ) about the body origin, r = √(x_V² + y_V²),
ξ = atan2(y_V, x_V), and binned into ``angle_step_rad`` bearings across the camera's
horizontal field of view: a bin's range is the median of its points; an empty bin is
NaN. The scan frame S is V: x forward (the body's heading), y left.

The scan's ``pose`` is the ground truth (x, y, yaw) at the frame time when the
recording has one (docs/conventions.md clocks: navdata time = camera time − offset).
The log's ``imu`` is the navdata's gyro and accelerometer made planar (``planar_imu``).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from tofmap.errors import TofmapError
from tofmap.read.report import ReadReport
from tofmap.scan2d.read.log import ImuSamples, ScanLog
from tofmap.scan2d.scan import Scan

DEFAULT_BAND_M = 0.05
DEFAULT_ANGLE_STEP_RAD = np.radians(0.5)
FOV_MARGIN_RAD = np.radians(3.0)


def level_rotation(R_WB: Rotation) -> Rotation:
    """T = Ry(θ)·Rx(φ): body → level virtual frame, from the body attitude's roll and pitch."""
    _, pitch, roll = R_WB.as_euler("ZYX")
    return Rotation.from_euler("YX", [pitch, roll])


def cut_scan(points_camera: np.ndarray, T_body_camera: np.ndarray, R_WB: Rotation, angles: np.ndarray,
             band_m: float = DEFAULT_BAND_M, timestamp: float = 0.0, pose=None) -> Scan:
    """One planar scan from a frame's points (M, 3), camera frame, metres; ``angles`` are
    the bin centres (rad, evenly spaced) in the level frame."""
    T = np.asarray(T_body_camera, dtype=float)
    level = level_rotation(R_WB)
    p_v = level.apply(points_camera @ T[:3, :3].T + T[:3, 3])
    height = level.apply(T[:3, 3])[2]
    band = p_v[np.abs(p_v[:, 2] - height) <= band_m]
    r = np.hypot(band[:, 0], band[:, 1])
    xi = np.arctan2(band[:, 1], band[:, 0])
    step = (angles[-1] - angles[0]) / (len(angles) - 1)
    k = np.round((xi - angles[0]) / step).astype(int)
    ok = (k >= 0) & (k < len(angles)) & (r > 0)
    k, r = k[ok], r[ok]
    ranges = np.full(len(angles), np.nan)
    if len(k):
        order = np.lexsort((r, k))                  # by bin, then by range
        k, r = k[order], r[order]
        bins, start, count = np.unique(k, return_index=True, return_counts=True)
        lo, hi = start + (count - 1) // 2, start + count // 2
        ranges[bins] = 0.5 * (r[lo] + r[hi])
    return Scan(float(timestamp), angles, ranges, pose=None if pose is None else np.asarray(pose, dtype=float))


def read_tof_scans(path: str | Path, band_m: float = DEFAULT_BAND_M,
                   angle_step_rad: float = DEFAULT_ANGLE_STEP_RAD, progress: bool = False,
                   lenient: bool = False) -> ScanLog:
    """Planar scans from every frame of the recording at ``path`` (any layout tofmap reads),
    levelled by its navigation (tofmap.nav.estimate.estimate_navigation). Frames the
    navigation does not cover are skipped and counted."""
    from tofmap.nav.estimate import estimate_navigation
    from tofmap.read.recording import open_recording
    from tofmap.sync import nav_poses_at

    path = Path(path)
    rec = open_recording(path, lenient=lenient)
    if rec.frames is None or len(rec.frames) == 0:
        raise TofmapError("the recording has no ToF frames", path=path)
    if rec.navdata is None:
        raise TofmapError("the recording has no navdata: the frames cannot be levelled", path=path)
    if band_m <= 0 or angle_step_rad <= 0:
        raise TofmapError("the band half-height and the bearing step must be positive")
    nav = estimate_navigation(rec.navdata)
    offset = rec.camera_offset_s
    T_WB, covered = nav_poses_at(nav.states, rec.frames.timestamps, offset)
    half = np.radians(rec.camera.fov_deg[0]) / 2 + FOV_MARGIN_RAD
    n = int(np.floor(2 * half / angle_step_rad)) + 1
    angles = -half + angle_step_rad * np.arange(n)
    gt_poses = _ground_truth_poses(rec, offset)
    report = ReadReport()
    report.merge(rec.report)
    scans = []
    for i in tqdm(range(len(rec.frames)), desc="ToF scans", unit="frame", disable=not progress):
        if not covered[i]:
            report.add("frames", "frames without navigation (skipped)", f"frame {i}")
            continue
        frame = rec.frames[i]
        scan = cut_scan(frame.points(), rec.camera.T_body_camera, Rotation.from_matrix(T_WB[i, :3, :3]), angles,
                        band_m, frame.t, None if gt_poses is None else gt_poses[i])
        if not scan.valid.any():
            report.add("frames", "frames with no point in the band (empty scans)", f"frame {i}")
        scans.append(scan)
    if not scans:
        raise TofmapError("no frame is covered by the navigation", path=path)
    notes = [f"band ±{band_m * 100:g} cm around the camera height, bearings every {np.degrees(angle_step_rad):g}°"
             f" over ±{np.degrees(half):.1f}°, levelled by the {nav.method} navigation's roll and pitch"]
    return ScanLog(path, "tof", scans, None, "ground truth" if gt_poses is not None else None, report, notes,
                   planar_imu(nav, offset))


def planar_imu(nav, camera_offset_s: float) -> ImuSamples:
    """The navigation's bias-corrected gyro and accelerometer as planar IMU samples on the
    camera clock: yaw rate ψ̇ = (sin φ·ω_y + cos φ·ω_z)/cos θ (ZYX Euler rates) and the
    specific force levelled by T = Ry(θ)·Rx(φ), whose horizontal part is the acceleration
    in the level heading frame (gravity acts along z only there)."""
    euler = nav.rotations().as_euler("ZYX")
    pitch, roll = euler[:, 1], euler[:, 2]
    w = nav.inputs.gyro
    yaw_rate = (np.sin(roll) * w[:, 1] + np.cos(roll) * w[:, 2]) / np.cos(pitch)
    f_level = Rotation.from_euler("YX", np.column_stack([pitch, roll])).apply(nav.inputs.accel)
    return ImuSamples(nav.inputs.t + camera_offset_s, yaw_rate, f_level[:, :2])


def _ground_truth_poses(rec, offset: float) -> np.ndarray | None:
    """(N, 3) ground-truth (x, y, yaw) at the frame times, None when there is no ground
    truth or it does not cover every frame."""
    gt = rec.ground_truth
    if gt is None:
        return None
    t = rec.frames.timestamps - offset
    if len(gt) < 2 or t.min() < gt.t[0] or t.max() > gt.t[-1]:
        return None
    g = gt.interpolate(t)
    yaw = g.rotations.as_euler("ZYX")[:, 0]
    return np.column_stack([g.positions[:, 0], g.positions[:, 1], yaw])
