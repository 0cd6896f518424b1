"""Parts of a recording: the frame view (start, max count, stride), the recording cut to
it, what `info` shows, and what a run writes."""
from __future__ import annotations

import json
import pickle
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy.spatial.transform import Rotation

from shared_data import SHARED
from tofmap.cli import main
from tofmap.errors import TofmapError
from tofmap.read.frames import SelectedFrames
from tofmap.read.frames_npz import NpzFrames, write_frame_index, write_npz_frame
from tofmap.read.frames_stack import NpyStackFrames, write_npy_stack
from tofmap.inspect.recording import format_summary, summarise
from tofmap.read.navdata_text import write_navdata_text
from tofmap.read.recording import open_recording
from tofmap.read.selection import NAVDATA_MARGIN_S, FrameSelection, select_recording
from tofmap.trajectory import Trajectory, read_tum, write_tum

ROOT = Path(__file__).resolve().parents[1]
TUM = SHARED / "tum_fr1_xyz_a"
N_FRAMES = 10
OFFSET_S = 0.05  # camera − navdata


def plane(k: int, shape=(12, 16)) -> np.ndarray:
    h, w = shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    return np.stack([(u - w / 2) * 0.01, (v - h / 2) * 0.01, np.full((h, w), 1.0 + 0.1 * k)], axis=-1)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """10 frames at 5 Hz from t = 1000.2 s, 5 s of navdata at 200 Hz and ground truth."""
    folder = tmp_path_factory.mktemp("rec")
    (folder / "recording.toml").write_text(f"[clock]\ncamera_offset_s = {OFFSET_S}\n")
    t = 1000.0 + np.arange(1000) / 200.0
    table = pd.DataFrame({"t": t, "ax": 0.0, "ay": 0.0, "az": 9.80665, "gz": 0.0})
    write_navdata_text(folder / "navdata.txt", table, {"t": "s", "ax": "g", "ay": "g", "az": "g", "gz": "deg/s"})
    fdir = folder / "frames"
    fdir.mkdir()
    names = [f"{k:06d}.npz" for k in range(N_FRAMES)]
    for k, name in enumerate(names):
        write_npz_frame(fdir / name, plane(k))
    write_frame_index(fdir, 1000.2 + np.arange(N_FRAMES) * 0.2, names)
    write_tum(folder / "groundtruth.tum", Trajectory(t, np.zeros((len(t), 3)), Rotation.identity(len(t))))
    return folder


def test_view_selects_start_stride_and_count(recording):
    source = NpzFrames(recording / "frames")
    view = SelectedFrames(source, start=2, max_frames=3, stride=3)
    np.testing.assert_array_equal(view.source_indices, [2, 5, 8])
    np.testing.assert_allclose(view.timestamps, source.timestamps[[2, 5, 8]])
    assert len(view) == 3 and view.format_name == "npz"
    frames = list(view)
    assert [f.index for f in frames] == [0, 1, 2]
    np.testing.assert_allclose(frames[1].xyz, source[5].xyz)
    assert view[-1].t == source.timestamps[8]
    assert view.describe(1).endswith("000005.npz")
    with pytest.raises(IndexError):
        view[3]
    assert len(SelectedFrames(source, start=7)) == 3                     # to the end
    assert len(SelectedFrames(source, max_frames=100, stride=4)) == 3    # 0, 4, 8


@pytest.mark.parametrize("kw, match", [
    ({"start": 10}, r"start frame 10 \(--start\) is past the last frame, 9 \(10 frames\)"),
    ({"start": -1}, "counted from 0"),
    ({"stride": 0}, r"stride 0 \(--stride\): it must be 1 or more"),
    ({"max_frames": 0}, r"at most 0 frames \(--max-frames\)"),
])
def test_out_of_range_selections_are_refused(recording, kw, match):
    with pytest.raises(TofmapError, match=match) as e:
        SelectedFrames(NpzFrames(recording / "frames"), **kw)
    assert e.value.path.endswith("frames")


def test_view_pickles_and_counts_what_its_source_holds(recording, tmp_path):
    view = SelectedFrames(NpzFrames(recording / "frames"), start=1, stride=2)
    again = pickle.loads(pickle.dumps(view))
    np.testing.assert_allclose(again[2].xyz, view[2].xyz)
    assert not hasattr(view, "intrinsics")   # only what the source has
    xyz = np.stack([plane(k) for k in range(4)]).astype(np.float32)
    write_npy_stack(tmp_path, np.arange(4.0), xyz)
    stack = NpyStackFrames(tmp_path)
    # a worker process is refused a source whose memory map pickling would copy: the view counts it
    assert SelectedFrames(stack, start=1).held_bytes() >= xyz.nbytes


def test_recording_cut_to_the_selection(recording):
    rec = open_recording(recording)
    assert select_recording(rec, FrameSelection()) is rec
    part = select_recording(rec, FrameSelection(start=2, max_frames=3, stride=2))
    np.testing.assert_allclose(part.frames.timestamps, 1000.2 + np.array([2, 4, 6]) * 0.2)
    nav_t = part.navdata.t
    last = part.frames.timestamps[-1] - OFFSET_S            # the last frame on the navdata clock
    assert nav_t[0] == rec.navdata.t[0]                     # from the still start
    assert last + NAVDATA_MARGIN_S - 0.005 < nav_t[-1] <= last + NAVDATA_MARGIN_S
    gt_t = part.ground_truth.t
    assert gt_t[0] >= 1000.6 - 1.05 and gt_t[-1] <= 1001.4 + 1.05 and len(gt_t) < len(rec.ground_truth)
    kept = part.selection
    assert (kept["first_frame"], kept["last_frame"], kept["frames"], kept["of_frames"]) == (2, 6, 3, 10)
    assert kept["navdata"]["samples"] == len(nav_t) and kept["navdata"]["of_samples"] == 1000
    text = format_summary(summarise(part))
    assert ("selection  frames 2–6, every 2nd: 3 of 10 (--start 2 --max-frames 3 --stride 2); navdata from its "
            "start to 2 s after the last frame") in text
    assert "frames     3 frames" in text


def test_a_selection_needs_frames(recording, tmp_path):
    with pytest.raises(TofmapError, match="leaves 1 frame .* at least 2"):
        select_recording(open_recording(recording), FrameSelection(start=9), min_frames=2)
    nav_only = tmp_path / "nav"
    nav_only.mkdir()
    (nav_only / "navdata.txt").write_bytes((recording / "navdata.txt").read_bytes())
    with pytest.raises(TofmapError, match="select ToF frames, and the recording has none"):
        select_recording(open_recording(nav_only), FrameSelection(max_frames=5))


def run_cli(capsys, *args) -> tuple[int, str, str]:
    try:
        main([str(a) for a in args])
        code = 0
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_refuses_bad_selections_in_one_line(recording, tmp_path, capsys):
    for args, match in [(["info", recording, "--start", "12"], "past the last frame, 9"),
                        (["register", recording, "-o", tmp_path / "r", "--start", "9"], "at least 2"),
                        (["info", recording, "--stride", "0"], "--stride"),
                        (["info", recording, "--rate", "5"], "is for folders of .ply/.pcd files")]:
        code, _, err = run_cli(capsys, *args)
        assert code == 2 and err.count("\n") == 1 and match in err, err
    assert not (tmp_path / "r").exists()


@pytest.mark.slow
def test_register_writes_which_frames_it_used(capsys, tmp_path):
    """The bundled recording, frames 10, 13, … (4 of them): the trajectory holds exactly those
    frames' times, selection.json their numbers, summary.json's notes the selection."""
    demo = ROOT / "data" / "demo"
    out = tmp_path / "run"
    code, text, err = run_cli(capsys, "register", demo, "-o", out, "--method", "1", "--start", "10",
                              "--max-frames", "4", "--stride", "3", "--map", "voxel", "--mesh", "none")
    assert code == 0, err
    frame_t = np.array([float(line.split()[0]) for line in (demo / "frames" / "frames.txt").read_text().splitlines()
                        if line and not line.startswith("#")])
    np.testing.assert_allclose(read_tum(out / "trajectory.tum").t, frame_t[[10, 13, 16, 19]])
    selection = json.loads((out / "selection.json").read_text())
    assert selection["source_frames"] == [10, 13, 16, 19] and selection["of_frames"] == 80
    summary = json.loads((out / "summary.json").read_text())
    assert "selection.json" in summary["files"] and summary["frames"] == 4
    assert any(n.startswith("selection: frames 10–19, every 3rd: 4 of 80") for n in summary["notes"])


def test_tum_part_has_the_frames_of_depth_txt():
    """The real TUM folder, --start 100 --max-frames 50 --stride 2: depth.txt's rows 100, 102, … 198."""
    if not TUM.is_dir():
        pytest.skip(f"shared data not found: {TUM}")
    rows = [line.split() for line in (TUM / "depth.txt").read_text().splitlines() if not line.startswith("#")]
    rec = open_recording(TUM)
    part = select_recording(rec, FrameSelection(start=100, max_frames=50, stride=2))
    np.testing.assert_array_equal(part.frames.timestamps, [float(r[0]) for r in rows[100:200:2]])
    assert part.frames.describe(1).endswith(rows[102][1])
    assert part.frames.intrinsics() == rec.frames.intrinsics()   # the depth layout's own, through the view
    assert part.frames[0].shape == (480, 640)
