"""Folders of .ply/.pcd frames without frames.txt: times from the file names, index names
with a frame rate, and the names refused with one clear line."""
from __future__ import annotations

import re
import shutil

import numpy as np
import open3d as o3d
import pytest

from shared_data import SHARED
from tofmap.cli import main
from tofmap.errors import TofmapError
from tofmap.read.frames_cloud import CloudFrames, parse_cloud_name
from tofmap.read.frames_npz import write_frame_index
from tofmap.inspect.recording import format_summary, summarise
from tofmap.read.recording import open_recording

BUNNY = SHARED / "bunny"


def write_cloud(path, n: int = 20, seed: int = 0):
    pts = np.random.default_rng(seed).uniform(0.5, 3.0, (n, 3))
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
    assert o3d.io.write_point_cloud(str(path), cloud)
    return pts


@pytest.mark.parametrize("name, pattern, prefix, t, index", [
    ("1700000000.123456.ply", "seconds", "", 1700000000.123456, None),
    ("1700000000.5.pcd", "seconds", "", 1700000000.5, None),           # decimals vary, as loggers print them
    ("1700000000.ply", "Unix seconds", "", 1700000000.0, None),
    ("1700000000123.pcd", "Unix milliseconds", "", 1700000000.123, None),
    ("1700000000123456.pcd", "Unix microseconds", "", 1700000000.123456, None),
    ("1700000000123456789.pcd", "Unix nanoseconds", "", 1700000000.123456789, None),
    ("1700000000_123456789.pcd", "Unix seconds and nanoseconds", "", 1700000000.123456789, None),
    ("cloud_1700000000.123.pcd", "seconds", "cloud_", 1700000000.123, None),
    ("12.25.ply", "seconds", "", 12.25, None),
    ("000123.ply", "index", "", None, 123),
    ("bun045.ply", "index", "bun", None, 45),
    ("scan2_000123.PLY", "index", "scan2_", None, 123),
    ("0000000001234.pcd", "index", "", None, 1234),                     # a leading zero: never a time stamp
])
def test_name_patterns(name, pattern, prefix, t, index):
    parsed = parse_cloud_name(name)
    assert (parsed.pattern, parsed.prefix, parsed.index) == (pattern, prefix, index)
    if t is None:
        assert parsed.t is None
    else:
        assert parsed.t == pytest.approx(t, abs=1e-6)


def test_names_without_a_number_and_odd_lengths():
    assert parse_cloud_name("scene.ply") is None
    with pytest.raises(TofmapError, match="11-digit number"):
        parse_cloud_name("12345678901.ply")


def test_time_named_folder_is_a_recording(tmp_path):
    """µs names written out of order, a scene.ply that is not a frame (counted), frames.txt absent."""
    stamps = [1700000000_300000, 1700000000_100000, 1700000000_200000]
    pts = {s: write_cloud(tmp_path / f"cloud_{s}.pcd", seed=k) for k, s in enumerate(stamps)}
    write_cloud(tmp_path / "scene.ply")
    rec = open_recording(tmp_path)
    assert rec.format == "cloud" and len(rec.frames) == 3
    np.testing.assert_allclose(rec.frames.timestamps, [1700000000.1, 1700000000.2, 1700000000.3], atol=1e-6)
    np.testing.assert_allclose(rec.frames[0].points(), pts[1700000000_100000], atol=1e-6)
    assert rec.frames.times_from == "file names: Unix microseconds after the prefix 'cloud_'"
    assert rec.report.count("frames", "cloud files without a number in the name, not read as frames") == 1
    text = format_summary(summarise(rec))
    assert "times    from the file names: Unix microseconds" in text and "scene.ply" in text


def test_index_names_need_a_rate(tmp_path):
    for k in (0, 1, 2, 3, 6):  # frames 4 and 5 missing: a gap
        write_cloud(tmp_path / f"{k:06d}.ply", seed=k)
    with pytest.raises(TofmapError, match=r"named by frame index \('000000.ply' … '000006.ply'\).*--rate HZ") as e:
        open_recording(tmp_path)
    assert e.value.path == str(tmp_path)
    rec = open_recording(tmp_path, rate_hz=5.0)
    np.testing.assert_allclose(rec.frames.timestamps, [0.0, 0.2, 0.4, 0.6, 1.2])
    assert rec.report.count("frames", "gaps") == 1
    for bad in (0.0, float("nan")):
        with pytest.raises(TofmapError, match="must be a number > 0"):
            CloudFrames(tmp_path, rate_hz=bad)


def test_mixed_and_duplicate_names_are_refused(tmp_path):
    write_cloud(tmp_path / "000001.ply")
    write_cloud(tmp_path / "1700000000.5.ply")
    with pytest.raises(TofmapError, match=r"mix patterns: '000001.ply' \(a frame index\) and '1700000000.5.ply' "
                                          r"\(a time in seconds\)"):
        CloudFrames(tmp_path)
    (tmp_path / "1700000000.5.ply").unlink()
    write_cloud(tmp_path / "cloud_000002.ply")
    with pytest.raises(TofmapError, match="after the prefix 'cloud_'"):
        CloudFrames(tmp_path, rate_hz=1)
    (tmp_path / "cloud_000002.ply").unlink()
    write_cloud(tmp_path / "000001.pcd")
    with pytest.raises(TofmapError, match="'000001.pcd' and '000001.ply' name the same frame index"):
        CloudFrames(tmp_path, rate_hz=1)


def test_milliseconds_and_seconds_do_not_mix(tmp_path):
    write_cloud(tmp_path / "1700000000123.pcd")
    write_cloud(tmp_path / "1700000000.2.pcd")
    with pytest.raises(TofmapError, match="a time in milliseconds"):
        CloudFrames(tmp_path)


def test_a_rate_where_the_times_are_known_is_refused(tmp_path):
    write_cloud(tmp_path / "1700000000.1.ply")
    with pytest.raises(TofmapError, match="frame rate .* is for files named by index only"):
        open_recording(tmp_path, rate_hz=10)
    listed = tmp_path / "listed"
    listed.mkdir()
    write_cloud(listed / "000000.ply")
    write_frame_index(listed, np.array([1.0]), ["000000.ply"])
    with pytest.raises(TofmapError, match="frames.txt gives the frames' times"):
        open_recording(listed, rate_hz=10)
    assert open_recording(listed).frames.times_from is None


def test_a_link_out_of_the_folder_is_refused(tmp_path):
    outside = tmp_path / "elsewhere.ply"
    write_cloud(outside)
    folder = tmp_path / "rec"
    folder.mkdir()
    (folder / "1700000000.1.ply").symlink_to(outside)
    with pytest.raises(TofmapError, match="link to a file outside the folder"):
        open_recording(folder)


def test_cli_gives_one_line(tmp_path, capsys):
    write_cloud(tmp_path / "000000.ply")
    write_cloud(tmp_path / "000001.ply")
    with pytest.raises(SystemExit) as e:
        main(["info", str(tmp_path)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and "--rate HZ" in err
    main(["info", str(tmp_path), "--rate", "4"])
    assert "2 frames at 4.00 Hz" in capsys.readouterr().out


def index_folder(folder, n: int = 8, ascii: bool = False, suffix: str = ".ply", points: int = 20):
    """``n`` frames of ``points`` points named 000000.ply …; the paths."""
    folder.mkdir(exist_ok=True)
    paths = [folder / f"{k:06d}{suffix}" for k in range(n)]
    for k, path in enumerate(paths):
        pts = np.random.default_rng(k).uniform(0.5, 3.0, (points, 3))
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        assert o3d.io.write_point_cloud(str(path), cloud, write_ascii=ascii)
    return paths


def cut(path, keep: int) -> None:
    """Keep the header and the first ``keep`` bytes after it."""
    data = path.read_bytes()
    end = data.index(b"end_header\n") + 11 if path.suffix == ".ply" else data.index(b"\n", data.index(b"DATA")) + 1
    path.write_bytes(data[:end + keep])


@pytest.mark.parametrize("keep, holds", [(7 * 24 + 10, 7), (7 * 24, 7), (0, 0)])
def test_truncated_binary_ply_is_refused(tmp_path, capfd, keep, holds):
    """open3d's binary PLY: 3 doubles (24 bytes) a vertex; cut mid-vertex, at a vertex boundary, after the header."""
    paths = index_folder(tmp_path)
    cut(paths[5], keep)
    rec = open_recording(tmp_path, rate_hz=5)
    assert rec.frames[4].xyz.shape == (20, 1, 3)
    with pytest.raises(TofmapError, match=f"cut short: the header announces 20 vertices, the file holds {holds}$") as e:
        rec.frames[5]
    assert e.value.frame == 5 and e.value.path.endswith("000005.ply")
    assert "RPly" not in capfd.readouterr().err


@pytest.mark.parametrize("drop, holds", [(12, 19), (1, 20), (6 * 27 + 20, 13)])
def test_truncated_ascii_ply_is_refused(tmp_path, capfd, drop, holds):
    """27-byte vertex lines cut inside the last line (a value lost), before its newline only
    (whole: read), and mid-file."""
    paths = index_folder(tmp_path)
    header = "ply\nformat ascii 1.0\nelement vertex 20\nproperty float x\nproperty float y\nproperty float z\n"
    data = (header + "end_header\n" + "1.000000 2.000000 3.000000\n" * 20).encode()
    paths[5].write_bytes(data[:-drop])
    rec = open_recording(tmp_path, rate_hz=5)
    if holds == 20:
        assert rec.frames[5].xyz.shape == (20, 1, 3)
        return
    with pytest.raises(TofmapError, match=f"announces 20 vertices, the file holds {holds}$") as e:
        rec.frames[5]
    assert e.value.frame == 5
    assert "RPly" not in capfd.readouterr().err


@pytest.mark.parametrize("ascii", [False, True])
def test_truncated_pcd_is_refused(tmp_path, ascii):
    """Binary PCD (3 floats a point) cut mid-point, and ASCII PCD cut mid-file (open3d reads the rest as garbage)."""
    paths = index_folder(tmp_path, ascii=ascii, suffix=".pcd")
    if ascii:
        paths[5].write_bytes(paths[5].read_bytes()[:-300])
    else:
        cut(paths[5], 9 * 12 + 5)
    rec = open_recording(tmp_path, rate_hz=5)
    with pytest.raises(TofmapError, match=r"cut short: the header announces 20 points, the file holds \d+$") as e:
        rec.frames[5]
    assert e.value.frame == 5 and e.value.path.endswith("000005.pcd")
    if not ascii:
        assert str(e.value).endswith("holds 9")


def test_big_endian_ply_is_read(tmp_path):
    pts = np.random.default_rng(3).uniform(0.5, 3.0, (6, 3))
    header = (b"ply\nformat binary_big_endian 1.0\nelement vertex 6\nproperty double x\nproperty double y\n"
              b"property double z\nend_header\n")
    (tmp_path / "000000.ply").write_bytes(header + pts.astype(">f8").tobytes())
    (tmp_path / "000001.ply").write_bytes(header + pts.astype(">f8").tobytes()[:-1])
    rec = open_recording(tmp_path, rate_hz=5)
    np.testing.assert_array_equal(rec.frames[0].points(), pts.astype(np.float32))
    with pytest.raises(TofmapError, match="announces 6 vertices, the file holds 5$"):
        rec.frames[1]


def test_cli_refuses_a_truncated_frame_in_one_line(tmp_path, capfd):
    paths = index_folder(tmp_path / "rec", n=10, points=2000)
    cut(paths[5], 35 * 24 + 4)
    with pytest.raises(SystemExit) as e:
        main(["info", str(tmp_path / "rec"), "--rate", "5", "--start", "5"])
    err = capfd.readouterr().err
    assert e.value.code != 0 and err.count("\n") == 1
    assert "000005.ply, frame 5: cut short: the header announces 2000 vertices, the file holds 35" in err
    with pytest.raises(SystemExit) as e:
        main(["register", str(tmp_path / "rec"), "--rate", "5", "--method", "3", "-o", str(tmp_path / "out")])
    err = capfd.readouterr().err
    assert e.value.code != 0 and "frame 5: cut short" in err.splitlines()[-1] and "RPly" not in err


def test_frames_the_denoising_empties_register(tmp_path, capfd):
    """20 scattered points a frame: KNN denoising removes them all (counted), and the run
    ends with an empty map rather than an error from the normals."""
    index_folder(tmp_path / "rec", n=4, points=20)
    main(["register", str(tmp_path / "rec"), "--rate", "5", "--method", "3", "-o", str(tmp_path / "out")])
    out = capfd.readouterr().out
    removed = re.search(r"points removed: range (\d+), knn (\d+)", out)
    assert removed and sum(map(int, removed.groups())) == 4 * 20, out
    assert "map 0 points" in out and (tmp_path / "out" / "trajectory.tum").exists()


@pytest.fixture(scope="module")
def bunny_folders(tmp_path_factory):
    """The Stanford bunny's three scans copied under their own index names and under time names."""
    if not BUNNY.is_dir():
        pytest.skip(f"shared data not found: {BUNNY}")
    root = tmp_path_factory.mktemp("bunny")
    (root / "index").mkdir()
    (root / "time").mkdir()
    for k, angle in enumerate(("000", "045", "090")):
        shutil.copy(BUNNY / f"bun{angle}.ply", root / "index" / f"bun{angle}.ply")
        shutil.copy(BUNNY / f"bun{angle}.ply", root / "time" / f"{1700000000 + k}.500000.ply")
    return root


def test_bunny_scans_as_a_folder(bunny_folders):
    """The real ASCII PLYs (with their extra range_grid element) read as frames, all their points kept."""
    by_index = open_recording(bunny_folders / "index", rate_hz=1.0)
    by_time = open_recording(bunny_folders / "time")
    assert by_index.format == by_time.format == "cloud"
    np.testing.assert_allclose(by_index.frames.timestamps, [0.0, 45.0, 90.0])
    np.testing.assert_allclose(by_time.frames.timestamps, [1700000000.5, 1700000001.5, 1700000002.5])
    for k, (angle, n) in enumerate((("000", 40256), ("045", 40097), ("090", 30379))):
        frame = by_index.frames[k]
        assert frame.xyz.shape == (n, 1, 3)
        np.testing.assert_array_equal(frame.xyz, by_time.frames[k].xyz)
