"""Write a complete synthetic recording (docs/recording.md) with exact ground truth."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import tomli_w
from tqdm import tqdm

from tofmap import __version__
from tofmap.atomic import atomic_write_text
from tofmap.errors import TofmapError
from tofmap.export import write_mesh
from tofmap.read.frames_npz import write_frame_index, write_npz_frame
from tofmap.read.navdata_text import write_navdata_text
from tofmap.runfolder import run_folder
import tofmap.sim.scenes as scenes
import tofmap.sim.sensors as sensors
from tofmap.sim.camera import ToFCamera
from tofmap.sim.config import SimConfig
from tofmap.sim.motion import Motion, build_motion
from tofmap.sim.psdrone import PSDRONE_RATE_HZ, write_psdrone_log
from tofmap.trajectory import write_tum

NAVDATA_LAYOUTS = ("tofmap", "psdrone")
SCENARIOS = ("workspace", "hallway", "flight", "yaw-holds", "wiggle", "loop", "door-loop")
_SCENES = {"workspace": scenes.room, "hallway": scenes.hallway, "flight": scenes.room, "yaw-holds": scenes.room,
           "wiggle": scenes.room, "loop": scenes.hallway,
           "door-loop": scenes.suite}
_DESCRIPTIONS = {
    "workspace": "rig on a chair in a furnished room, still, then turned 360° about the vertical",
    "hallway": "rig pushed 49 m along a 60 m corridor with door recesses, windows and dark floor tiles",
    "flight": "quadrotor in a furnished room: take-off, two figure-eights with yaw swings, landing",
    "yaw-holds": "static attitude test: rig on a chair holding yaw 0°, 90°, 180° and 270° for 30 s each",
    "wiggle": "rig held by hand in a furnished room, turned back and forth about all three axes for 40 s "
              "(for the clock offset)",
    "loop": "rig at the hallway's closed end facing the end wall, turned, carried 5 m down the corridor, turned, "
            "carried back on a line 0.4 m aside to face the end wall again (a loop that closes: for the pose graph)",
    "door-loop": "rig carried out of the furnished room through its open door into a corridor, down it and back, "
                 "and through the door into the room again to face the door as at the start (for the pose graph)",
}


def frame_times(duration_s: float, fps: float) -> np.ndarray:
    """True frame instants τ (s since the recording start): the middle of each 1/fps slot."""
    return (np.arange(int(np.floor(duration_s * fps + 1e-9))) + 0.5) / fps


def simulate(scenario: str, out: str | Path, seed: int = 0, frames: int | None = None, still_s: float = 30.0,
             progress: bool = False, config: SimConfig | None = None, overwrite: bool = False,
             navdata_layout: str = "tofmap") -> Path:
    """Simulate ``scenario`` and write the recording folder ``out`` whole or not at all
    (``tofmap.runfolder.run_folder``; ``overwrite`` replaces a recording tofmap wrote there).

    ``frames`` truncates the recording to that many camera frames (duration frames/fps,
    the still period first); ``still_s`` is the still period at the start (s).
    ``navdata_layout`` "psdrone" writes navdata.txt as the study's ps_drone logger
    (tofmap.sim.psdrone, at its 197 Hz). Returns ``out``. Raises TofmapError for an unknown scenario, a non-empty ``out``
    (without ``overwrite``) or more frames than the scenario has.
    """
    cfg = config or SimConfig()
    if navdata_layout not in NAVDATA_LAYOUTS:
        raise TofmapError(f"unknown navdata layout '{navdata_layout}'; known: {', '.join(NAVDATA_LAYOUTS)}")
    if navdata_layout == "psdrone":
        cfg = dataclasses.replace(cfg, clock=dataclasses.replace(cfg.clock, navdata_rate_hz=PSDRONE_RATE_HZ))
    if scenario not in SCENARIOS:
        raise TofmapError(f"unknown scenario '{scenario}'; known: {', '.join(SCENARIOS)}")
    out = Path(out)
    motion = build_motion(scenario, still_s)
    fps = cfg.camera.fps
    available = len(frame_times(motion.duration_s, fps))
    if frames is not None and not 1 <= frames <= available:
        raise TofmapError(f"frames must be 1–{available} for '{scenario}' with a {still_s:g} s still period, "
                          f"got {frames}")
    duration = motion.duration_s if frames is None else frames / fps
    scene = _SCENES[scenario]()

    with run_folder(out, overwrite=overwrite, command=f"tofmap simulate {scenario} --seed {seed}") as tmp:
        nav = sensors.synthesize(motion, scene, cfg, np.random.default_rng([seed, 0]), duration)
        if navdata_layout == "psdrone":
            write_psdrone_log(tmp / "navdata.txt", nav.table, np.random.default_rng([seed, 3]))
        else:
            write_navdata_text(tmp / "navdata.txt", nav.table, sensors.FILE_UNITS)
        gt = motion.trajectory(cfg.clock.t0, nav.true_t - cfg.clock.t0)
        write_tum(tmp / "groundtruth.tum", gt, comment=(
            f"ground truth of tofmap simulate '{scenario}' seed {seed}: world <- body\n"
            "time: true time = the navdata clock without its jitter (s)"))
        write_mesh(tmp / "scene.ply", scene.mesh)
        stamps = _write_frames(tmp / "frames", motion, scene, cfg, seed, duration, progress)
        atomic_write_text(tmp / "recording.toml", tomli_w.dumps(
            _metadata(scenario, seed, still_s, duration, len(stamps), cfg, motion, nav)))
    return out


def _write_frames(folder: Path, motion: Motion, scene: scenes.Scene, cfg: SimConfig, seed: int, duration: float,
                  progress: bool) -> np.ndarray:
    """Render and write every frame at its true time; return the camera-clock stamps."""
    tau = frame_times(duration, cfg.camera.fps)
    clk = cfg.clock
    jitter = np.random.default_rng([seed, 2]).standard_normal(len(tau)) * clk.camera_jitter_s
    stamps = clk.t0 + tau + clk.camera_offset_s + np.clip(jitter, -0.4 / cfg.camera.fps, 0.4 / cfg.camera.fps)
    render_frames(folder, scene, cfg, motion.trajectory(0.0, tau).matrices(), stamps, seed, progress)
    return stamps


def render_frames(folder: Path, scene: scenes.Scene, cfg: SimConfig, T_WB: np.ndarray, stamps: np.ndarray,
                  seed: int, progress: bool, desc: str = "simulating frames") -> None:
    """Ray-cast frame k at the body pose ``T_WB[k]`` (4 × 4, world ← body) with the camera's
    noise drawn from ``(seed, 1, k)``, and write the frames (npz: depth with the pinhole
    intrinsics) and their index with ``stamps`` (s) into the new folder ``folder``."""
    folder.mkdir()
    camera = ToFCamera(scene, cfg.camera)
    intrinsics = (cfg.camera.fx, cfg.camera.fy, cfg.camera.cx, cfg.camera.cy)  # frames are pinhole: store depth
    names = []
    for k in tqdm(range(len(T_WB)), disable=not progress, desc=desc, unit="frame"):
        img = camera.render(T_WB[k], np.random.default_rng([seed, 1, k]))
        names.append(f"{k:06d}.npz")
        amplitude = img.amplitude if cfg.camera.write_amplitude else None
        write_npz_frame(folder / names[-1], img.xyz, img.confidence, amplitude, intrinsics=intrinsics)
    write_frame_index(folder, stamps, names)


def camera_table(cam) -> dict:
    """recording.toml's [camera] of a simulated Pico Flexx (``CameraConfig``): size, field of
    view, range, rate, the pinhole intrinsics the frames were rendered with and T_body_camera."""
    return {"model": "pmd Pico Flexx", "width": cam.width, "height": cam.height,
            "fov_deg": list(cam.fov_deg), "range_m": list(cam.range_m), "fps": cam.fps,
            "fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy,
            "T_body_camera": [list(row) for row in cam.T_body_camera]}


def _metadata(scenario: str, seed: int, still_s: float, duration: float, n_frames: int, cfg: SimConfig,
              motion: Motion, nav: sensors.Navdata) -> dict:
    cam, clk = cfg.camera, cfg.clock
    return {
        "recording": {"name": scenario, "description": _DESCRIPTIONS[scenario],
                      "created_by": f"tofmap simulate {__version__}"},
        "camera": camera_table(cam),
        "clock": {"camera_offset_s": 0.0,
                  "notes": "simulated; no offset is known — the true one is [simulation] camera_offset_s"},
        "ground_truth": {"file": "groundtruth.tum", "frame": "world <- body", "clock": "true time (navdata)"},
        "simulation": {
            "scenario": scenario, "seed": seed, "still_s": float(still_s), "duration_s": float(duration),
            "frames": n_frames, "t0": clk.t0, "scene": "scene.ply",
            "frame_time": "true instant of frame k = t0 + (k + 0.5) / fps; stamp = that + camera_offset_s + jitter",
            "camera_offset_s": clk.camera_offset_s, "camera_jitter_s": clk.camera_jitter_s,
            "navdata_jitter_s": clk.navdata_jitter_s,
            "events_t": {name: clk.t0 + tau for name, tau in motion.events.items()},
            "outliers": nav.injected["outliers"],
            "injected": {k: v for k, v in nav.injected.items() if k != "outliers"},
            "config": dataclasses.asdict(cfg),
        },
    }
