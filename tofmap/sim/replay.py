"""Hybrid recordings: a real flight's navdata written unchanged, ToF frames ray-cast at
its ground-truth camera poses (``tofmap simulate replay``).

Frames (docs/simulation.md, "Replaying a real flight"):

- G, the motion-capture world of the source's ground truth (z up, metres);
- M, the tracked rigid body (marker): the ground truth is T_GM;
- B, tofmap's body frame (x forward, y left, z up) in which the navdata are expressed;
- C, the camera (docs/conventions.md), T_BC the mounting;
- S, the scene: G translated by ``mocap_to_scene_m`` (no rotation, no scale).

The marker's rotation on the body, R_BM, is the one the source's navigation finds: the
navigation (``tofmap nav``'s defaults) is aligned to the ground truth by
``tofmap.evaluation.attitude.align`` (R_GM ≈ A · R_WB · R_BM; R_BM is the identity where
the ground truth already tracks the body). The marker's origin is taken as the body's.
The body's pose in the scene, T_SB = shift · T_GM · T_MB, is what is ray-cast (× T_BC)
and written as the hybrid's ground truth (world ← body).

Motion-capture dropouts (the held poses the reader drops, and any other gap of the
ground truth longer than ``DROPOUT_S``) are bridged by interpolation for ray-casting, and
the frames inside them are listed; ``tofmap evaluate`` does not bridge such gaps, so
those frames are not evaluated.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import tomli_w
from scipy.spatial.transform import Rotation

from tofmap import __version__
from tofmap.atomic import atomic_write_text
from tofmap.errors import TofmapError
from tofmap.evaluation.attitude import align
from tofmap.evaluation.navigation import overlap
from tofmap.export import write_mesh
from tofmap.nav.estimate import estimate_navigation
from tofmap.read.navdata_text import write_navdata_text
from tofmap.read.recording import Recording, open_recording
from tofmap.runfolder import run_folder
import tofmap.sim.scenes as scenes
from tofmap.sim.config import SimConfig
from tofmap.sim.record import camera_table, frame_times, render_frames
from tofmap.trajectory import Trajectory, write_tum

#: horizontal clearance kept between the flight's box and the walls or furniture, and
#: the clearance above it (m)
MARGIN_M = 0.5
CEILING_CLEARANCE_M = 0.3
#: a ground-truth gap longer than this is a dropout: 2 × ``tofmap evaluate``'s association
#: window (0.02 s), the longest gap it bridges
DROPOUT_S = 0.04
#: when the frames are (only where both the navdata and the ground truth are)
FRAME_RATE_NOTE = "frame k at t_start + (k + 0.5) / fps, stamped at that instant (camera offset 0)"


@dataclasses.dataclass
class Placement:
    """How the flight sits in the furnished room: scene = mocap world + ``shift`` (m); the
    room's boxes scaled by ``scale`` about its centre; ``removed``: the furniture boxes
    within the flight's box with the margins (left out)."""

    shift: np.ndarray
    scale: float
    removed: int


def marker_on_body(rec: Recording, t: np.ndarray, rotations: Rotation) -> Rotation:
    """R_BM (marker → body) as the alignment of the navigation's attitude ``rotations``
    (R_WB at times ``t``, s) to the ground truth finds it; the identity where the ground
    truth tracks the body (every layout but ardrone_autonomy's)."""
    gt = rec.ground_truth
    sel = overlap(t, gt)
    if sel.sum() < 10:
        raise TofmapError("the navigation and the ground truth share fewer than 10 samples in time: "
                          "cannot align them", path=rec.path)
    _, b = align(rotations[sel], gt.interpolate(t[sel]).rotations, with_body_offset=rec.format == "ardrone-mat")
    return b


def place_flight(positions: np.ndarray) -> tuple[scenes.Scene, Placement]:
    """The furnished room built around camera positions (N, 3, mocap world, m): the
    flight's horizontal centre at the room's centre, the floor at the mocap's z = 0 (or
    5 cm below the lowest position, if that is lower), the room scaled up where the flight's
    box with ``MARGIN_M`` around it and ``CEILING_CLEARANCE_M`` above does not fit, and the
    furniture within that box left out (the walls, floor and ceiling always stay)."""
    lo, hi = positions.min(axis=0), positions.max(axis=0)
    floor_z = min(0.0, float(lo[2]) - 0.05)
    half = np.array([scenes.ROOM_HALF_X_M, scenes.ROOM_HALF_Y_M])
    scale = float(max(1.0, *((hi[:2] - lo[:2]) / 2 + MARGIN_M) / half,
                      (hi[2] - floor_z + CEILING_CLEARANCE_M) / scenes.CEILING_M))
    shift = -np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, floor_z])
    box_lo = np.array([lo[0] + shift[0] - MARGIN_M, lo[1] + shift[1] - MARGIN_M, 0.0])
    box_hi = hi + shift + np.array([MARGIN_M, MARGIN_M, CEILING_CLEARANCE_M])
    interior_lo = np.array([-half[0], -half[1], 0.0]) * scale
    interior_hi = np.array([half[0], half[1], scenes.CEILING_M]) * scale
    kept, removed = scenes.Builder(), 0
    for a, b, reflectivity in scenes.room_boxes().boxes:
        a, b = a * scale, b * scale
        furniture = np.all(a >= interior_lo - 1e-9) and np.all(b <= interior_hi + 1e-9)
        if furniture and np.all(a < box_hi) and np.all(b > box_lo):
            removed += 1
            continue
        kept.box(a, b, reflectivity)
    return kept.build("furnished room (replay)"), Placement(shift, scale, removed)


def dropouts(gt: Trajectory, start: float, stop: float) -> list[tuple[float, float]]:
    """The ground truth's gaps longer than ``DROPOUT_S`` that overlap [start, stop] (s)."""
    gap = np.flatnonzero(np.diff(gt.t) > DROPOUT_S)
    return [(float(gt.t[k]), float(gt.t[k + 1])) for k in gap if gt.t[k + 1] > start and gt.t[k] < stop]


def replay(source: str | Path | Recording, out: str | Path, seed: int = 0, config: SimConfig | None = None,
           frames: int | None = None, progress: bool = False, overwrite: bool = False) -> Path:
    """Write the hybrid recording ``out`` of the real recording ``source`` (a path, read as
    ``open_recording`` reads it, or a Recording): its navdata unchanged, ToF frames at
    ``config.camera.fps`` ray-cast in the furnished room (``place_flight``) at the ground
    truth's camera poses with the simulator's camera noise (seed ``seed``), and the ground
    truth as world ← body in the scene frame. ``frames``: at most that many. Returns ``out``."""
    cfg = config or SimConfig()
    rec = source if isinstance(source, Recording) else open_recording(source)
    if rec.navdata is None:
        raise TofmapError("the source has no navdata to replay", path=rec.path)
    if rec.ground_truth is None or len(rec.ground_truth) < 2:
        raise TofmapError("the source has no ground truth: the frames are ray-cast at its poses", path=rec.path)
    gt = rec.ground_truth
    nav = estimate_navigation(rec.navdata)
    t_nav = nav.states["t"].to_numpy()
    R_BM = marker_on_body(rec, t_nav, nav.rotations())
    body = Trajectory(gt.t, gt.positions, gt.rotations * R_BM.inv())      # T_GB = T_GM · T_MB
    start, stop = max(t_nav[0], gt.t[0]), min(t_nav[-1], gt.t[-1])
    fps = cfg.camera.fps
    t_frames = start + frame_times(max(stop - start, 0.0), fps)[:frames]
    if len(t_frames) < 2:
        raise TofmapError(f"the navdata and the ground truth overlap for {max(stop - start, 0):.2f} s: "
                          f"fewer than 2 frames at {fps:g} Hz", path=rec.path)
    T_GB = body.interpolate(t_frames).matrices()
    T_BC = np.asarray(cfg.camera.T_body_camera, float)
    scene, placement = place_flight((T_GB @ T_BC)[:, :3, 3])
    T_SG = np.eye(4)
    T_SG[:3, 3] = placement.shift
    held = dropouts(gt, t_frames[0], t_frames[-1])
    in_dropout = [k for k, t in enumerate(t_frames) if any(a < t < b for a, b in held)]
    command = f"tofmap simulate replay {rec.path} --seed {seed}"
    with run_folder(out, inputs=[rec.path], overwrite=overwrite, command=command) as tmp:
        table = rec.navdata.table
        write_navdata_text(tmp / "navdata.txt", table, rec.navdata.file_units, float_format="%.17g")
        scene_body = Trajectory(gt.t, body.positions + placement.shift, body.rotations)
        write_tum(tmp / "groundtruth.tum", scene_body, comment=(
            f"ground truth of {rec.path} (motion capture) as the body's: world (scene) <- body\n"
            "scene = motion-capture world + mocap_to_scene_m; body = marker x T_body_marker^-1; source clock"))
        write_mesh(tmp / "scene.ply", scene.mesh)
        render_frames(tmp / "frames", scene, cfg, T_SG @ T_GB, t_frames, seed, progress, "ray-casting frames")
        atomic_write_text(tmp / "recording.toml", tomli_w.dumps(_metadata(
            rec, cfg, seed, t_frames, placement, R_BM, held, in_dropout)))
    return Path(out)


def _metadata(rec: Recording, cfg: SimConfig, seed: int, t_frames: np.ndarray, placement: Placement,
              R_BM: Rotation, held: list[tuple[float, float]], in_dropout: list[int]) -> dict:
    cam = cfg.camera
    T_BM = np.eye(4)
    T_BM[:3, :3] = R_BM.as_matrix()
    return {
        "recording": {"name": f"replay of {Path(rec.path).name}",
                      "description": "real navdata, ToF frames ray-cast at the motion-capture poses",
                      "created_by": f"tofmap simulate replay {__version__}"},
        "camera": camera_table(cam),
        "clock": {"camera_offset_s": 0.0, "notes": "frames are stamped at the instants they are ray-cast"},
        "ground_truth": {"file": "groundtruth.tum", "frame": "world <- body", "clock": "source clock"},
        "replay": {
            "source": str(Path(rec.path).resolve()), "source_format": rec.format, "seed": seed,
            "navdata": "the source's navdata as read, unchanged, in its file units",
            "T_body_marker": T_BM.tolist(), "mocap_to_scene_m": placement.shift.tolist(),
            "scene": "scene.ply", "scene_scale": placement.scale, "furniture_removed": placement.removed,
            "frame_time": FRAME_RATE_NOTE, "frames": len(t_frames),
            "mocap_dropouts_s": [list(d) for d in held], "frames_in_mocap_dropouts": in_dropout,
            "camera": dataclasses.asdict(cam),
        },
    }
