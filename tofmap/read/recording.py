"""A recording: navdata, ToF frames, camera model and optional ground truth, whatever
layout the folder uses (docs/recording.md). ``open_recording`` picks the reader."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tofmap.errors import TofmapError
from tofmap.read.frames import FrameSource
from tofmap.read.navdata_profile import (LOG_SUFFIXES, NOT_LOGS, Profile, is_navdata_log, navdata_logs, read_navdata,
                                         resolve_profile)
from tofmap.read.navdata_text import NavData
from tofmap.read.paths import inside
from tofmap.read.report import ReadReport
from tofmap.read.schema import check_recording_toml
from tofmap.read.text import read_text, read_toml
from tofmap.trajectory import Trajectory, read_tum

FORMATS = ("tofmap", "ardrone-mat", "npz", "npy-stack", "mat", "cloud", "tum", "navdata", "rosbag")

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


@dataclass
class Recording:
    """Everything a recording holds. ``frames`` is lazy (``len``, index, iterate); the
    ground truth of a recording folder is read from ``ground_truth_file`` when first
    used; navdata read from ``navdata_file`` (by ``open_recording``) can be released once
    used (``release_navdata``) and is read again if asked for. Setting either holds what
    is set."""

    path: Path
    format: str
    navdata: NavData | None
    frames: FrameSource | None
    camera: CameraModel
    ground_truth: Trajectory | None
    meta: dict
    report: ReadReport
    ground_truth_file: Path | None = None
    navdata_file: Path | None = None
    navdata_lenient: bool = False
    navdata_profile: object = None   # the profile it was read with (tofmap.read.navdata_profile), None: detected
    #: the part of the recording kept (tofmap.read.selection.select_recording), None: all of it
    selection: dict | None = None
    #: how it was read: the options of ``open_recording`` that differ from their defaults
    #: (JSON-ready; runs store them so that it is read again the same way)
    read_options: dict = field(default_factory=dict)

    def release_navdata(self) -> None:
        """Drop the navdata when it is ``navdata_file``'s as read (it is read again if
        used); navdata set otherwise (.mat, TUM accelerometer, by hand) stays held."""
        if self._navdata_from_file and self._navdata is not None:
            self._navdata, self._navdata_released = None, True

    @property
    def camera_offset_s(self) -> float:
        """Known offset, camera clock − navdata clock (s), from recording.toml."""
        return float(self.meta.get("clock", {}).get("camera_offset_s", 0.0))


def _get_navdata(rec: Recording) -> NavData | None:
    if getattr(rec, "_navdata_released", False):
        rec._navdata = read_navdata(rec.navdata_file, lenient=rec.navdata_lenient, profile=rec.navdata_profile)
        rec._navdata_released = False
    return rec._navdata


def _set_navdata(rec: Recording, value: NavData | None) -> None:
    rec._navdata, rec._navdata_released, rec._navdata_from_file = value, False, False


def _get_ground_truth(rec: Recording) -> Trajectory | None:
    if getattr(rec, "_ground_truth_pending", False):
        rec._ground_truth, rec._ground_truth_pending = read_tum(rec.ground_truth_file), False
    return rec._ground_truth


def _set_ground_truth(rec: Recording, value: Trajectory | None) -> None:
    rec._ground_truth, rec._ground_truth_pending = value, False


# properties set after the dataclass is made, so that they are not taken for defaults
Recording.navdata = property(_get_navdata, _set_navdata)
Recording.ground_truth = property(_get_ground_truth, _set_ground_truth)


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


def _frames_folder(folder: Path) -> Path:
    return folder / "frames" if (folder / "frames").is_dir() else folder


def _index_suffix(index: Path) -> str:
    """Suffix of the first file named in a ``t file`` list ('' when none)."""
    for line in read_text(index).splitlines():
        s = line.strip()
        if s and not s.startswith("#"):
            parts = s.split()
            return Path(parts[1]).suffix.lower() if len(parts) == 2 else ""
    return ""


def _is_ardrone_mat(path: Path) -> bool:
    import scipy.io

    try:
        return "topicsOut" in {name for name, *_ in scipy.io.whosmat(path)}
    except Exception:
        return False


def _ardrone_mat(folder: Path) -> Path | None:
    """The one ardrone_autonomy export (a .mat holding ``topicsOut``) in ``folder``, beside
    any other .mat files (noise tests, post-processed copies); None without one; several
    are an error asking for the file."""
    flights = [m for m in sorted(folder.glob("*.mat")) if _is_ardrone_mat(m)]
    if len(flights) > 1:
        raise TofmapError(f"{len(flights)} ardrone_autonomy exports ({', '.join(m.name for m in flights)}): "
                          "give the one to read as the recording", path=folder)
    return flights[0] if flights else None


def detect_format(path: Path, navdata_profile: Profile | None = None) -> str:
    """The layout of a recording path, from the files it holds (a text file is a navdata
    log when a known profile, or ``navdata_profile``, reads its header)."""
    from tofmap.read.rosbag import is_bag

    if is_bag(path):
        return "rosbag"
    if path.is_file():
        if path.suffix.lower() == ".mat" and _is_ardrone_mat(path):
            return "ardrone-mat"
        if path.suffix.lower() == ".mat":
            return "mat"  # frames: the study's DepthData cells or X/Y/Z (the reader names what is missing)
        if path.suffix.lower() == ".rrf":
            from tofmap.read.royale_depthdata import RRF_ADVICE

            raise TofmapError(RRF_ADVICE, path=path)
        if path.name in NOT_LOGS:
            raise TofmapError(f"{path.name} is part of a recording, not one: give its folder", path=path)
        if path.suffix.lower() in LOG_SUFFIXES or is_navdata_log(path, navdata_profile):
            return "navdata"  # a text log: its reader says what is wrong with a header it cannot read
        raise TofmapError("a recording is a folder (or an ardrone_autonomy .mat export, or a navdata log whose "
                          "header a navdata profile reads: see docs/recording.md)", path=path)
    if (path / "recording.toml").exists() and (path / "frames" / "frames.txt").exists() \
            and _index_suffix(path / "frames" / "frames.txt") == ".npz":
        return "tofmap"
    if (path / "depth.txt").exists():
        return "tum"
    fdir = _frames_folder(path)
    if (fdir / "frames.npy").exists():
        return "npy-stack"
    if (fdir / "frames.txt").exists():
        suffix = _index_suffix(fdir / "frames.txt")
        by_suffix = {".npz": "npz", ".ply": "cloud", ".pcd": "cloud", ".mat": "mat"}
        if suffix in by_suffix:
            return by_suffix[suffix]
    mats = sorted(fdir.glob("*.mat"))
    if mats:
        return "ardrone-mat" if _ardrone_mat(fdir) is not None else "mat"
    from tofmap.read.frames_cloud import has_named_clouds

    if has_named_clouds(fdir):
        return "cloud"
    rrf = sorted(fdir.glob("*.rrf"))
    if rrf:
        from tofmap.read.royale_depthdata import RRF_ADVICE

        raise TofmapError(RRF_ADVICE, path=rrf[0])
    if (path / "navdata.txt").exists() or navdata_logs(path, navdata_profile):
        return "tofmap"
    bags = sorted(p.name for p in path.iterdir() if p.is_file() and is_bag(p))
    if bags:
        raise TofmapError(f"a folder holding ROS bag file(s) ({', '.join(bags[:3])}) but no metadata.yaml: give the "
                          "bag file itself, or restore the ROS2 bag's metadata.yaml", path=path)
    raise TofmapError("cannot tell the recording's layout: expected recording.toml + frames/, depth.txt, "
                      "frames.npy, frames.txt, .mat files, .ply/.pcd files named by time or index, a ROS bag "
                      "(.bag, or a ROS2 bag folder with metadata.yaml), or navdata.txt (see docs/recording.md)",
                      path=path)


def _open_frames(fmt: str, path: Path, camera: CameraModel, rate_hz: float | None = None) -> FrameSource | None:
    fdir = _frames_folder(path)
    if fmt in ("tofmap", "npz"):
        from tofmap.read.frames_npz import INDEX_NAME, NpzFrames

        return NpzFrames(fdir) if (fdir / INDEX_NAME).exists() else None
    if fmt == "npy-stack":
        from tofmap.read.frames_stack import NpyStackFrames

        return NpyStackFrames(fdir)
    if fmt == "mat":
        from tofmap.read.frames_mat import open_mat_frames

        return open_mat_frames(path if path.is_file() else fdir)
    if fmt == "cloud":
        from tofmap.read.frames_cloud import CloudFrames

        return CloudFrames(fdir, rate_hz)
    if fmt == "tum":
        from tofmap.read.tum_rgbd import TumDepthFrames

        intrinsics = {k: getattr(camera, k) for k in ("fx", "fy", "cx", "cy", "depth_scale", "distortion")
                      if getattr(camera, k) is not None}
        return TumDepthFrames(path, intrinsics=intrinsics or None)
    return None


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
    if format is not None and format not in FORMATS:
        raise TofmapError(f"unknown format '{format}'; known: {', '.join(FORMATS)}")
    profile = resolve_profile(navdata_profile)
    user_profile = profile if isinstance(profile, Profile) else None
    fmt = format or detect_format(path, user_profile)
    if topics and fmt != "rosbag":
        raise TofmapError(f"topics (--topics) are for ROS bags; this recording's layout is '{fmt}'", path=path)
    if rate_hz is not None and fmt != "cloud":
        raise TofmapError(f"a frame rate (--rate) is for folders of .ply/.pcd files named by index; this "
                          f"recording's layout is '{fmt}'", path=path)
    folder = recording_folder(path)
    meta = _load_meta(folder)
    toml_path = folder / "recording.toml"
    camera = CameraModel.from_toml(meta.get("camera", {}))
    report = ReadReport()
    navdata: NavData | None = None
    ground_truth: Trajectory | None = None
    navdata_file: Path | None = None

    if fmt == "ardrone-mat":
        from tofmap.read.ardrone_mat import read_ardrone_mat

        mat = path if path.is_file() else _ardrone_mat(_frames_folder(path))
        navdata, ground_truth = read_ardrone_mat(mat)
        frames = None
    elif fmt == "rosbag":
        from tofmap.read.rosbag import open_rosbag

        bag = open_rosbag(path, topics, {k: getattr(camera, k) for k in ("fx", "fy", "cx", "cy")
                                         if getattr(camera, k) is not None})
        frames, navdata, ground_truth = bag.frames, bag.navdata, bag.ground_truth
        report.merge(bag.report)
        if bag.intrinsics is not None:  # the bag's CameraInfo is the camera
            for k in ("fx", "fy", "cx", "cy", "distortion"):
                setattr(camera, k, bag.intrinsics[k])
    else:
        frames = _open_frames(fmt, path, camera, rate_hz)
        if frames is not None:
            frames.declared_shape = tuple(meta.get("camera", {}).get(k) for k in ("height", "width"))
            if frames.report is not None:
                report.merge(frames.report)
        nav_file = path if fmt == "navdata" and path.is_file() else _named_file(folder, meta, "navdata", toml_path)
        nav_file = nav_file or _navdata_log(folder, toml_path, user_profile)
        if nav_file is not None and nav_file.exists():
            navdata = read_navdata(nav_file, lenient=lenient, profile=profile)
            navdata_file = nav_file
        elif fmt == "tum" and (folder / "accelerometer.txt").exists():
            from tofmap.read.tum_rgbd import read_tum_accelerometer

            navdata = read_tum_accelerometer(folder / "accelerometer.txt")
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
    rec = Recording(path=path, format=fmt, navdata=navdata, frames=frames, camera=camera,
                    ground_truth=ground_truth, meta=meta, report=report, ground_truth_file=ground_truth_file,
                    navdata_file=navdata_file, navdata_lenient=lenient, navdata_profile=profile)
    rec._navdata_from_file = navdata_file is not None
    rec._ground_truth_pending = ground_truth_file is not None
    rec.read_options = read_options(format, lenient, rate_hz, navdata_profile, topics)
    return rec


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
