"""A recording: navdata, ToF frames, camera model and optional ground truth, whatever
layout the folder uses (docs/recording.md). ``open_recording`` picks the reader."""
from __future__ import annotations

import copy
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tofmap.errors import TofmapError
from tofmap.read.frames import FrameSource
from tofmap.read.layouts import LAYOUT_OPTIONS, RECORDING_LAYOUTS, OpenOptions
from tofmap.read.navdata_profile import Profile, navdata_logs, read_navdata, resolve_profile
from tofmap.read.navdata_text import NavData
from tofmap.read.paths import inside
from tofmap.read.report import ReadReport
from tofmap.read.schema import check_recording_toml
from tofmap.text import read_toml
from tofmap.trajectory import Trajectory, read_tum

FORMATS = RECORDING_LAYOUTS.names

#: camera → body for a camera looking along body +x (docs/conventions.md)
DEFAULT_T_BODY_CAMERA = [[0.0, 0.0, 1.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]]


@dataclass
class CameraModel:
    """The ToF camera: image size (px), field of view (deg, H × V), range (m), frame
    rate (Hz), mounting T_body_camera (4 × 4, camera → body) and, for depth-image
    layouts, pinhole intrinsics (px) and depth scale (units per metre)."""

    model: str = "pmd Pico Flexx"
    width: int = 224
    height: int = 171
    fov_deg: tuple[float, float] = (62.0, 45.0)
    range_m: tuple[float, float] = (0.1, 4.0)
    fps: float = 5.0
    T_body_camera: np.ndarray = field(default_factory=lambda: np.array(DEFAULT_T_BODY_CAMERA))
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    depth_scale: float | None = None
    distortion: list[float] | None = None

    @classmethod
    def from_toml(cls, section: dict) -> "CameraModel":
        """The camera of a ``[camera]`` section checked by ``check_recording_toml``."""
        cam = cls(**{k: v for k, v in section.items() if k != "T_body_camera"})
        if "T_body_camera" in section:
            cam.T_body_camera = np.asarray(section["T_body_camera"], dtype=float)
        return cam


class Recording:
    """Everything a recording holds. ``frames`` is lazy (``len``, index, iterate). With
    ``from_files`` (``open_recording``) the ground truth is read from ``ground_truth_file``
    when first used, and navdata read from ``navdata_file`` can be released once used
    (``release_navdata``) and is read again if asked for. Setting either holds what is set.
    ``navdata_profile``: the profile it was read with (tofmap.read.navdata_profile), None:
    detected; ``selection``: the part of the recording kept
    (tofmap.read.selection.select_recording), None: all of it; ``read_options``: the
    options of ``open_recording`` that differ from their defaults (JSON-ready; runs store
    them so that it is read again the same way)."""

    def __init__(self, path: Path, format: str, navdata: NavData | None, frames: FrameSource | None,
                 camera: CameraModel, ground_truth: Trajectory | None, meta: dict, report: ReadReport,
                 ground_truth_file: Path | None = None, navdata_file: Path | None = None,
                 navdata_lenient: bool = False, navdata_profile: object = None, selection: dict | None = None,
                 read_options: dict | None = None, from_files: bool = False):
        self.path, self.format, self.frames, self.camera = path, format, frames, camera
        self.meta, self.report = meta, report
        self.ground_truth_file, self.navdata_file = ground_truth_file, navdata_file
        self.navdata_lenient, self.navdata_profile = navdata_lenient, navdata_profile
        self.selection = selection
        self.read_options = {} if read_options is None else read_options
        self.navdata, self.ground_truth = navdata, ground_truth
        self._navdata_from_file = from_files and navdata_file is not None
        self._ground_truth_pending = from_files and ground_truth_file is not None

    @property
    def navdata(self) -> NavData | None:
        if self._navdata_released:
            self._navdata = read_navdata(self.navdata_file, lenient=self.navdata_lenient,
                                         profile=self.navdata_profile)
            self._navdata_released = False
        return self._navdata

    @navdata.setter
    def navdata(self, value: NavData | None) -> None:
        self._navdata, self._navdata_released, self._navdata_from_file = value, False, False

    @property
    def ground_truth(self) -> Trajectory | None:
        if self._ground_truth_pending:
            self._ground_truth, self._ground_truth_pending = read_tum(self.ground_truth_file), False
        return self._ground_truth

    @ground_truth.setter
    def ground_truth(self, value: Trajectory | None) -> None:
        self._ground_truth, self._ground_truth_pending = value, False

    def replace(self, **changes) -> "Recording":
        """A copy with the attributes in ``changes`` set (e.g. ``navdata=None``); the
        original is left as it is."""
        new = copy.copy(self)
        for name, value in changes.items():
            if not hasattr(new, name):
                raise AttributeError(f"Recording has no attribute {name!r}")
            setattr(new, name, value)
        return new

    def release_navdata(self) -> None:
        """Drop the navdata when it is ``navdata_file``'s as read (it is read again if
        used); navdata set otherwise (.mat, TUM accelerometer, by hand) stays held."""
        if self._navdata_from_file and self._navdata is not None:
            self._navdata, self._navdata_released = None, True

    @property
    def camera_offset_s(self) -> float:
        """Known offset, camera clock − navdata clock (s), from recording.toml."""
        return float(self.meta.get("clock", {}).get("camera_offset_s", 0.0))


def _named_file(folder: Path, meta: dict, section: str, toml_path: Path) -> Path | None:
    """The file ``[section] file`` of recording.toml names (inside the recording), or None;
    a name of something that is not a regular file is refused naming the key."""
    name = meta.get(section, {}).get("file")
    if not name:
        return None
    path = inside(folder, name, toml_path)
    if path.exists() and not path.is_file():
        raise TofmapError(f"[{section}] file '{name}' is not a regular file (a folder, FIFO or device)",
                          path=toml_path)
    return path


def _load_meta(folder: Path) -> dict:
    """``recording.toml`` checked against the schema (tofmap.read.schema); {} without one."""
    toml_path = folder / "recording.toml"
    if not toml_path.exists():
        return {}
    meta = read_toml(toml_path)
    check_recording_toml(meta, toml_path)
    return meta


def _navdata_log(folder: Path, toml_path: Path, profile: Profile | None) -> Path | None:
    """``navdata.txt``, else the one text log in ``folder`` whose header a navdata profile
    (``profile`` too) reads (several are an error: recording.toml's [navdata] file names one)."""
    if (folder / "navdata.txt").exists():
        return folder / "navdata.txt"
    logs = navdata_logs(folder, profile)
    if len(logs) > 1:
        raise TofmapError(f"{len(logs)} navdata logs ({', '.join(p.name for p in logs)}); name the one to read "
                          f"in [navdata] file of {toml_path.name}", path=folder)
    return logs[0] if logs else None


def recording_folder(path: str | Path) -> Path:
    """The folder a recording is read from: ``path`` itself, or the folder of a recording
    given as a file (an ardrone_autonomy .mat), whose recording.toml and ground truth
    are read from there too."""
    path = Path(path)
    return path if path.is_dir() else path.parent


def open_recording(path: str | Path, format: str | None = None, lenient: bool = False,
                   rate_hz: float | None = None, navdata_profile=None,
                   topics: dict[str, str] | None = None) -> Recording:
    """Open a recording of any supported layout (``format`` forces one of FORMATS).
    Navdata is read now; frames and a ground-truth file when used. ``rate_hz``: the
    frame rate (Hz) of a folder of cloud files named by index, which hold no times.
    ``navdata_profile``: the navdata's column profile (a name or a TOML file; default:
    detected from its header, tofmap.read.navdata_profile). ``topics``: a ROS bag's
    topics by role (tofmap.read.rosbag.ROLES; default: found by message type)."""
    path = Path(path)
    if not path.exists():
        raise TofmapError("no such recording", path=path)
    forced = RECORDING_LAYOUTS.layout(format) if format is not None else None
    profile = resolve_profile(navdata_profile)
    user_profile = profile if isinstance(profile, Profile) else None
    layout = forced or RECORDING_LAYOUTS.detect(path, user_profile)
    fmt = layout.name
    given = {"topics": bool(topics), "rate_hz": rate_hz is not None}
    for option, use in LAYOUT_OPTIONS.items():
        if given[option] and option not in layout.accepts:
            raise TofmapError(f"{use}; this recording's layout is '{fmt}'", path=path)
    folder = recording_folder(path)
    meta = _load_meta(folder)
    toml_path = folder / "recording.toml"
    camera = CameraModel.from_toml(meta.get("camera", {}))
    report = ReadReport()
    declared_shape = tuple(meta.get("camera", {}).get(k) for k in ("height", "width"))
    opened = layout.open(path, camera, OpenOptions(rate_hz, topics, declared_shape))
    frames, navdata, ground_truth = opened.frames, opened.navdata, opened.ground_truth
    navdata_file: Path | None = None
    if opened.report is not None:
        report.merge(opened.report)
    if opened.intrinsics is not None:  # the recording's own camera intrinsics are the camera's
        for k in ("fx", "fy", "cx", "cy", "distortion"):
            setattr(camera, k, opened.intrinsics[k])
    if opened.looks_for_navdata_log:
        nav_file = opened.navdata_file or _named_file(folder, meta, "navdata", toml_path)
        nav_file = nav_file or _navdata_log(folder, toml_path, user_profile)
        if nav_file is not None and nav_file.exists():
            navdata = read_navdata(nav_file, lenient=lenient, profile=profile)
            navdata_file = nav_file
        elif opened.spare_navdata is not None:
            navdata = opened.spare_navdata(folder)
    if navdata_profile is not None and navdata_file is None:
        raise TofmapError(f"a navdata profile (--navdata-profile) is for navdata logs, and this recording "
                          f"('{fmt}' layout) reads none", path=path)
    if navdata is not None:
        report.merge(navdata.report)

    gt_file = _named_file(folder, meta, "ground_truth", toml_path)
    candidates = [gt_file] if gt_file else [folder / "groundtruth.tum", folder / "groundtruth.txt"]
    ground_truth_file = next((p for p in candidates if p.exists()), None) if ground_truth is None else None
    if frames is not None and len(frames) > 1:
        dt = np.diff(frames.timestamps)
        period = float(np.median(dt))
        gaps = np.flatnonzero(dt > 2.5 * period)
        if len(gaps):
            f = report.finding("frames", "gaps", detail=f"longest {dt[gaps].max():.3f} s; a gap is > 2.5× "
                               f"the median frame period {period * 1e3:.1f} ms")
            for k in gaps:
                f.add(f"frame {k + 1}")
    return Recording(path=path, format=fmt, navdata=navdata, frames=frames, camera=camera,
                     ground_truth=ground_truth, meta=meta, report=report, ground_truth_file=ground_truth_file,
                     navdata_file=navdata_file, navdata_lenient=lenient, navdata_profile=profile,
                     read_options=read_options(format, lenient, rate_hz, navdata_profile, topics), from_files=True)


def read_options(format: str | None, lenient: bool, rate_hz: float | None, navdata_profile, topics) -> dict:
    """``open_recording``'s options that differ from the defaults, JSON-ready (a profile
    file as its absolute path), to read a recording again as it was read."""
    profile = navdata_profile
    if isinstance(profile, (str, Path)) and Path(profile).is_file():
        profile = str(Path(profile).resolve())
    elif profile is not None and not isinstance(profile, str):
        profile = getattr(profile, "name", str(profile))  # a profile given as an object: its name
    options = {"format": format, "lenient": lenient or None, "rate_hz": rate_hz, "navdata_profile": profile,
               "topics": dict(topics) if topics else None}
    return {k: v for k, v in options.items() if v is not None}
