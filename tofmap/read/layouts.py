"""The recording layouts tofmap reads and the clues that tell them apart, in the order
they are tried (docs/recording.md). Each layout's reader is imported only when that
layout is opened."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

from tofmap.errors import TofmapError
from tofmap.read.frames import FrameSource
from tofmap.read.navdata_profile import LOG_SUFFIXES, NOT_LOGS, Profile, is_navdata_log, navdata_logs
from tofmap.read.navdata_text import NavData
from tofmap.read.registry import Clue, Layout, Registry
from tofmap.read.report import ReadReport
from tofmap.text import read_text
from tofmap.trajectory import Trajectory

if TYPE_CHECKING:
    from tofmap.read.recording import CameraModel

#: the layout-specific options of open_recording, and what each is for
LAYOUT_OPTIONS = {"topics": "topics (--topics) are for ROS bags",
                  "rate_hz": "a frame rate (--rate) is for folders of .ply/.pcd files named by index"}

INTRINSICS = ("fx", "fy", "cx", "cy")


@dataclass(frozen=True)
class OpenOptions:
    """How to open a layout: the frame rate of clouds named by index, a ROS bag's topics
    by role, and the frame shape recording.toml declares (height, width; None: not said)."""

    rate_hz: float | None = None
    topics: dict[str, str] | None = None
    declared_shape: tuple[int | None, int | None] = (None, None)


@dataclass
class Opened:
    """What a layout's reader gives the recording. ``navdata_file``: a navdata log given
    as the recording itself; ``looks_for_navdata_log``: whether the recording folder's
    navdata log is read (not when the layout's file holds the navdata);
    ``spare_navdata(folder)``: navdata read when there is no navdata log;
    ``intrinsics``: the camera's, when the recording holds them."""

    frames: FrameSource | None = None
    navdata: NavData | None = None
    ground_truth: Trajectory | None = None
    report: ReadReport | None = None
    navdata_file: Path | None = None
    looks_for_navdata_log: bool = True
    spare_navdata: Callable[[Path], NavData | None] | None = None
    intrinsics: dict | None = None


def frames_folder(folder: Path) -> Path:
    """Where a recording's frames are: ``frames/`` when it has one, else the folder itself."""
    return folder / "frames" if (folder / "frames").is_dir() else folder


def index_suffix(index: Path) -> str:
    """Suffix of the first file named in a ``t file`` list ('' when none)."""
    for line in read_text(index).splitlines():
        s = line.strip()
        if s and not s.startswith("#"):
            parts = s.split()
            return Path(parts[1]).suffix.lower() if len(parts) == 2 else ""
    return ""


def is_ardrone_mat(path: Path) -> bool:
    """Whether a .mat file is an ardrone_autonomy export (holds ``topicsOut``)."""
    import scipy.io

    try:
        return "topicsOut" in {name for name, *_ in scipy.io.whosmat(path)}
    except Exception:
        return False


def ardrone_export(folder: Path) -> Path | None:
    """The one ardrone_autonomy export in ``folder``, beside any other .mat files (noise
    tests, post-processed copies); None without one; several are an error asking for the file."""
    flights = [m for m in sorted(folder.glob("*.mat")) if is_ardrone_mat(m)]
    if len(flights) > 1:
        raise TofmapError(f"{len(flights)} ardrone_autonomy exports ({', '.join(m.name for m in flights)}): "
                          "give the one to read as the recording", path=folder)
    return flights[0] if flights else None


def _rrf_advice(path: Path) -> TofmapError:
    from tofmap.read.royale_depthdata import RRF_ADVICE

    return TofmapError(RRF_ADVICE, path=path)


def _is_bag(path: Path, _profile) -> bool:
    from tofmap.read.rosbag import is_bag

    return is_bag(path)


def _is_mat_file(path: Path, _profile) -> bool:
    return path.is_file() and path.suffix.lower() == ".mat"


def _is_ardrone_file(path: Path, profile) -> bool:
    return _is_mat_file(path, profile) and is_ardrone_mat(path)


def _refuse_rrf_file(path: Path, _profile) -> bool:
    if path.is_file() and path.suffix.lower() == ".rrf":
        raise _rrf_advice(path)
    return False


def _refuse_part_of_recording(path: Path, _profile) -> bool:
    if path.is_file() and path.name in NOT_LOGS:
        raise TofmapError(f"{path.name} is part of a recording, not one: give its folder", path=path)
    return False


def _is_navdata_log_file(path: Path, profile: Profile | None) -> bool:
    """A text log: its reader says what is wrong with a header it cannot read."""
    return path.is_file() and (path.suffix.lower() in LOG_SUFFIXES or is_navdata_log(path, profile))


def _refuse_other_file(path: Path, _profile) -> bool:
    if path.is_file():
        raise TofmapError("a recording is a folder (or an ardrone_autonomy .mat export, or a navdata log whose "
                          "header a navdata profile reads: see docs/recording.md)", path=path)
    return False


def _is_tofmap_folder(path: Path, _profile) -> bool:
    index = path / "frames" / "frames.txt"
    return (path / "recording.toml").exists() and index.exists() and index_suffix(index) == ".npz"


def _has_tum_depth(path: Path, _profile) -> bool:
    return (path / "depth.txt").exists()


def _has_npy_stack(path: Path, _profile) -> bool:
    return (frames_folder(path) / "frames.npy").exists()


def _lists(*suffixes: str) -> Callable[[Path, object], bool]:
    """A clue: frames.txt lists files with one of ``suffixes``."""
    def detects(path: Path, _profile) -> bool:
        index = frames_folder(path) / "frames.txt"
        return index.exists() and index_suffix(index) in suffixes

    return detects


def _holds_ardrone_export(path: Path, _profile) -> bool:
    return ardrone_export(frames_folder(path)) is not None


def _holds_mat_files(path: Path, _profile) -> bool:
    return any(frames_folder(path).glob("*.mat"))


def _holds_named_clouds(path: Path, _profile) -> bool:
    from tofmap.read.frames_cloud import has_named_clouds

    return has_named_clouds(frames_folder(path))


def _refuse_rrf_folder(path: Path, _profile) -> bool:
    rrf = sorted(frames_folder(path).glob("*.rrf"))
    if rrf:
        raise _rrf_advice(rrf[0])
    return False


def _holds_navdata_log(path: Path, profile: Profile | None) -> bool:
    return (path / "navdata.txt").exists() or bool(navdata_logs(path, profile))


def _refuse_bags_without_metadata(path: Path, profile) -> bool:
    bags = sorted(p.name for p in path.iterdir() if p.is_file() and _is_bag(p, profile))
    if bags:
        raise TofmapError(f"a folder holding ROS bag file(s) ({', '.join(bags[:3])}) but no metadata.yaml: give the "
                          "bag file itself, or restore the ROS2 bag's metadata.yaml", path=path)
    return False


def _frames(source: FrameSource | None, options: OpenOptions) -> Opened:
    if source is not None:
        source.declared_shape = options.declared_shape
    return Opened(frames=source, report=None if source is None else source.report)


def _open_npz(path: Path, _camera: CameraModel, options: OpenOptions) -> Opened:
    from tofmap.read.frames_npz import INDEX_NAME, NpzFrames

    fdir = frames_folder(path)
    return _frames(NpzFrames(fdir) if (fdir / INDEX_NAME).exists() else None, options)


def _open_npy_stack(path: Path, _camera: CameraModel, options: OpenOptions) -> Opened:
    from tofmap.read.frames_stack import NpyStackFrames

    return _frames(NpyStackFrames(frames_folder(path)), options)


def _open_mat(path: Path, _camera: CameraModel, options: OpenOptions) -> Opened:
    from tofmap.read.frames_mat import open_mat_frames

    return _frames(open_mat_frames(path if path.is_file() else frames_folder(path)), options)


def _open_cloud(path: Path, _camera: CameraModel, options: OpenOptions) -> Opened:
    from tofmap.read.frames_cloud import CloudFrames

    return _frames(CloudFrames(frames_folder(path), options.rate_hz), options)


def _tum_accelerometer(folder: Path) -> NavData | None:
    from tofmap.read.tum_rgbd import read_tum_accelerometer

    return read_tum_accelerometer(folder / "accelerometer.txt") if (folder / "accelerometer.txt").exists() else None


def _open_tum(path: Path, camera: CameraModel, options: OpenOptions) -> Opened:
    from tofmap.read.tum_rgbd import TumDepthFrames

    intrinsics = {k: getattr(camera, k) for k in (*INTRINSICS, "depth_scale", "distortion")
                  if getattr(camera, k) is not None}
    opened = _frames(TumDepthFrames(path, intrinsics=intrinsics or None), options)
    opened.spare_navdata = _tum_accelerometer
    return opened


def _open_navdata(path: Path, _camera: CameraModel, _options: OpenOptions) -> Opened:
    return Opened(navdata_file=path if path.is_file() else None)


def _open_ardrone_mat(path: Path, _camera: CameraModel, _options: OpenOptions) -> Opened:
    from tofmap.read.ardrone_mat import read_ardrone_mat

    navdata, ground_truth = read_ardrone_mat(path if path.is_file() else ardrone_export(frames_folder(path)))
    return Opened(navdata=navdata, ground_truth=ground_truth, looks_for_navdata_log=False)


def _open_rosbag(path: Path, camera: CameraModel, options: OpenOptions) -> Opened:
    from tofmap.read.rosbag import open_rosbag

    bag = open_rosbag(path, options.topics, {k: getattr(camera, k) for k in INTRINSICS
                                             if getattr(camera, k) is not None})
    return Opened(frames=bag.frames, navdata=bag.navdata, ground_truth=bag.ground_truth, report=bag.report,
                  looks_for_navdata_log=False, intrinsics=bag.intrinsics)


RECORDING_LAYOUTS = Registry("format", [
    Layout("tofmap", "recording.toml + frames/ of .npz frames, or a folder of navdata only", _open_npz),
    Layout("ardrone-mat", "an ardrone_autonomy MATLAB export (topicsOut), or its folder", _open_ardrone_mat),
    Layout("npz", ".npz frames listed in frames.txt", _open_npz),
    Layout("npy-stack", "a frames.npy stack of organised point clouds", _open_npy_stack),
    Layout("mat", ".mat frames: Royale DepthData cells or X/Y/Z variables", _open_mat),
    Layout("cloud", ".ply/.pcd frames listed in frames.txt or named by time or index", _open_cloud,
           frozenset({"rate_hz"})),
    Layout("tum", "a TUM RGB-D folder (depth.txt, depth/*.png)", _open_tum),
    Layout("navdata", "a navdata log alone", _open_navdata),
    Layout("rosbag", "a ROS1 .bag or a ROS2 bag folder (metadata.yaml)", _open_rosbag, frozenset({"topics"})),
], [
    Clue(_is_bag, "rosbag"),
    Clue(_is_ardrone_file, "ardrone-mat"),
    Clue(_is_mat_file, "mat"),
    Clue(_refuse_rrf_file),
    Clue(_refuse_part_of_recording),
    Clue(_is_navdata_log_file, "navdata"),
    Clue(_refuse_other_file),
    Clue(_is_tofmap_folder, "tofmap"),
    Clue(_has_tum_depth, "tum"),
    Clue(_has_npy_stack, "npy-stack"),
    Clue(_lists(".npz"), "npz"),
    Clue(_lists(".ply", ".pcd"), "cloud"),
    Clue(_lists(".mat"), "mat"),
    Clue(_holds_ardrone_export, "ardrone-mat"),
    Clue(_holds_mat_files, "mat"),
    Clue(_holds_named_clouds, "cloud"),
    Clue(_refuse_rrf_folder),
    Clue(_holds_navdata_log, "tofmap"),
    Clue(_refuse_bags_without_metadata),
], unknown="cannot tell the recording's layout: expected recording.toml + frames/, depth.txt, frames.npy, "
           "frames.txt, .mat files, .ply/.pcd files named by time or index, a ROS bag (.bag, or a ROS2 bag folder "
           "with metadata.yaml), or navdata.txt (see docs/recording.md)")
