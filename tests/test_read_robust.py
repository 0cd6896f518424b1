"""Bad input to the read layer is one TofmapError naming the file (and line, frame or
key), never a traceback or a partial read: recording.toml's schema, calib.toml, text
encodings, a navdata clock going back, frame files, paths leaving the recording,
strict PNG decoding; and property tests mutating recording.toml, frames.txt, .npz and
PNG frames."""
from __future__ import annotations

import codecs
import io
import os
import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from PIL import Image

from tofmap.errors import TofmapError
from tofmap.nav.calibration import Calibration, SensorCalibration
from tofmap.read.frames_npz import write_npz_frame
from tofmap.read.navdata_text import read_navdata_text
from tofmap.read.recording import open_recording
from tofmap.read.tum_rgbd import TumDepthFrames, read_tum_accelerometer
from tofmap.scan2d.read import read_scans
from tofmap.sim import simulate
from tofmap.trajectory import read_tum

ROOT = Path(__file__).resolve().parents[1]
BOM = codecs.BOM_UTF8
MUTATION = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def simulated(tmp_path_factory) -> Path:
    return simulate("workspace", tmp_path_factory.mktemp("robust") / "rec", frames=3, still_s=1)


@pytest.fixture
def rec(simulated, tmp_path) -> Path:
    """A fresh copy of the simulated recording (3 frames, 0.6 s of navdata)."""
    return Path(shutil.copytree(simulated, tmp_path / "rec", ignore=shutil.ignore_patterns("scene.ply")))


def error_of(call, *args, **kwargs) -> TofmapError:
    with pytest.raises(TofmapError) as e:
        call(*args, **kwargs)
    return e.value


def edit_toml(rec: Path, old: str, new: str) -> None:
    path = rec / "recording.toml"
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


# --- recording.toml schema -------------------------------------------------------
def test_the_simulators_and_the_demos_recording_toml_are_valid(rec):
    from tofmap.read.schema import check_recording_toml

    check_recording_toml(tomllib.loads((ROOT / "data" / "demo" / "recording.toml").read_text()), Path("demo"))
    r = open_recording(rec)
    assert r.camera.fps == 5.0 and r.camera.width == 224 and "simulation" in r.meta


@pytest.mark.parametrize("old, new, message", [
    ("camera_offset_s = 0.0", "camera_ofset_s = 0.0",
     "recording.toml: [clock] unknown key 'camera_ofset_s' (did you mean 'camera_offset_s'?)"),
    ("[camera]", "[camra]", "recording.toml: unknown section 'camra' (did you mean [camera]?)"),
    ('frame = "world <- body"', 'fram = "world <- body"', "[ground_truth] unknown key 'fram' (did you mean 'frame'?)"),
    ('scenario = "workspace"', 'scenaro = "workspace"', "[simulation] unknown key 'scenaro'"),
    ("fps = 5.0", 'fps = "5"', "field 'camera.fps': expected a finite number > 0, found '5'"),
    ("fps = 5.0", "fps = 0.0", "field 'camera.fps': expected a finite number > 0, found 0.0"),
    ("width = 224", "width = 1.5", "field 'camera.width': expected a positive integer, found 1.5"),
    ("height = 171", "height = true", "field 'camera.height': expected a positive integer, found True"),
    ("range_m = [", 'range_m = "x"\nold_range = [', "field 'camera.range_m': expected two numbers [near, far]"),
    ("fov_deg = [", "fov_deg = [200.0, 45.0]\nold_fov = [", "field 'camera.fov_deg': expected two numbers"),
    ("fx = ", "fx = -1.0\nold_fx = ", "field 'camera.fx': expected a finite number > 0"),
    ("cx = ", "cx = nan\nold_cx = ", "field 'camera.cx': expected a finite number, found nan"),
    ("[camera]", "[camera]\ndepth_scale = 0", "field 'camera.depth_scale': expected a finite number > 0"),
    ("[clock]", "[clock]\nnotes2 = 1", "[clock] unknown key 'notes2' (did you mean 'notes'?)"),
])
def test_recording_toml_schema(rec, old, new, message):
    edit_toml(rec, old, new)
    err = error_of(open_recording, rec)
    assert message in str(err) and str(err).count("\n") == 0


def test_range_must_be_near_before_far(rec):
    text = (rec / "recording.toml").read_text()
    meta = tomllib.loads(text)
    start = text.index("range_m = [")
    end = text.index("]", start) + 1
    (rec / "recording.toml").write_text(text[:start] + "range_m = [4.0, 0.1]" + text[end:])
    assert meta["camera"]["range_m"] == [0.1, 4.0]
    assert "0 <= near < far" in str(error_of(open_recording, rec))


def test_width_that_does_not_match_the_frames_names_the_frame_file_and_both_sizes(rec):
    edit_toml(rec, "width = 224", "width = 100")
    r = open_recording(rec)
    err = error_of(r.frames.__getitem__, 0)
    assert "000000.npz" in str(err) and "224×171" in str(err) and "width = 100" in str(err) and err.frame == 0


@pytest.mark.parametrize("section, name", [("navdata", "../navdata.txt"), ("navdata", "/etc/hostname"),
                                           ("ground_truth", "../../groundtruth.tum")])
def test_recording_toml_paths_stay_inside_the_recording(rec, section, name):
    with open(rec / "recording.toml", "a") as f:
        f.write(f'\n[{section}]\nfile = "{name}"\n' if section == "navdata" else "")
    if section == "ground_truth":
        edit_toml(rec, 'file = "groundtruth.tum"', f'file = "{name}"')
    err = error_of(open_recording, rec)
    assert f"'{name}' leaves the folder" in str(err) and "recording.toml" in str(err)


# --- calib.toml -------------------------------------------------------------------
def calibration() -> Calibration:
    s = SensorCalibration(bias=[0.1, 0, 0], noise_std=[1, 1, 1], noise_density=[1, 1, 1],
                          bias_instability=[0, 0, 0], allan_tau_min_s=[1, 1, 1],
                          range_seen=[[0, 1], [0, 1], [0, 1]])
    return Calibration(still_start_s=0.0, still_end_s=5.0, rate_hz=200.0, sensors={"gyro": s},
                       suggested_cutoffs_hz={"attitude": 0.5})


def test_a_calibration_with_an_undetermined_figure_is_not_written(tmp_path):
    cal = calibration()
    cal.sensors["gyro"].bias = [0.1, float("nan"), 0.0]
    with pytest.raises(TofmapError, match="sensors.gyro.bias undetermined"):
        cal.save(tmp_path / "calib.toml")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("old, new, message", [
    ("rate_hz = 200.0", "rate_hzz = 200.0", "unknown key 'rate_hzz' (did you mean 'rate_hz'?)"),
    ("rate_hz = 200.0", 'rate_hz = "fast"', "field 'rate_hz': expected a finite number > 0, found 'fast'"),
    ("still_end_s = 5.0", "still_end_s = nan", "field 'still_end_s': expected a finite number, found nan"),
    ("[sensors.gyro]", "[sensors.gyr]", "[sensors] unknown key 'gyr' (did you mean 'gyro'?)"),
    ("bias = [", "bias = [inf, 0, 0]\nold = [", "field 'sensors.gyro.bias': expected 3 finite numbers"),
    ("bias = [", "bais = [", "[sensors.gyro] unknown key 'bais' (did you mean 'bias'?)"),
])
def test_calibration_file_errors_are_one_line(tmp_path, old, new, message):
    path = tmp_path / "calib.toml"
    calibration().save(path)
    assert Calibration.load(path).sensors["gyro"].bias == [0.1, 0, 0]
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))
    err = error_of(Calibration.load, path)
    assert message in str(err) and "calib.toml" in str(err) and "\n" not in str(err)


# --- text encodings ---------------------------------------------------------------
def add_bom(path: Path) -> None:
    path.write_bytes(BOM + path.read_bytes())


def test_a_byte_order_mark_is_accepted_in_every_recording_text_input(rec):
    plain = open_recording(rec)
    for name in ("recording.toml", "navdata.txt", "frames/frames.txt", "groundtruth.tum"):
        add_bom(rec / name)
    r = open_recording(rec)
    assert list(r.navdata.table.columns) == list(plain.navdata.table.columns) and not r.report.lines()
    np.testing.assert_array_equal(r.navdata.t, plain.navdata.t)
    np.testing.assert_array_equal(r.frames.timestamps, plain.frames.timestamps)
    assert r.meta == plain.meta and len(r.ground_truth) == len(plain.ground_truth)


def test_a_byte_order_mark_is_accepted_in_tum_scan_and_calibration_files(tmp_path):
    (tmp_path / "depth").mkdir()
    Image.fromarray(np.full((4, 5), 5000, np.uint16)).save(tmp_path / "depth" / "1.png")
    (tmp_path / "depth.txt").write_bytes(BOM + b"# depth\n1.0 depth/1.png\n")
    assert TumDepthFrames(tmp_path)[0].xyz[0, 0, 2] == pytest.approx(1.0)
    (tmp_path / "accelerometer.txt").write_bytes(BOM + b"# t ax ay az\n1.0 0 -9.8 0\n1.1 0 -9.8 0\n")
    assert len(read_tum_accelerometer(tmp_path / "accelerometer.txt").table) == 2
    (tmp_path / "gt.txt").write_bytes(BOM + b"# t tx ty tz qx qy qz qw\n1 0 0 0 0 0 0 1\n2 0 0 0 0 0 0 1\n")
    assert len(read_tum(tmp_path / "gt.txt")) == 2
    ranges = " ".join(["1.0"] * 4)
    (tmp_path / "scans.txt").write_bytes(BOM + f"1.0 -0.5 0.1 {ranges}\n2.0 -0.5 0.1 {ranges}\n".encode())
    assert len(read_scans(tmp_path / "scans.txt")) == 2
    flaser = "FLASER 3 1.0 2.0 3.0 0 0 0 0 0 0 {t} host {t}\n"
    (tmp_path / "log.clf").write_bytes(BOM + "".join(flaser.format(t=t) for t in (1, 2)).encode())
    assert read_scans(tmp_path / "log.clf").format == "carmen"
    calibration().save(tmp_path / "calib.toml")
    add_bom(tmp_path / "calib.toml")
    assert Calibration.load(tmp_path / "calib.toml").rate_hz == 200.0


@pytest.mark.parametrize("name", ["recording.toml", "navdata.txt", "frames/frames.txt", "groundtruth.tum"])
@pytest.mark.parametrize("junk, offset", [(b"ab\x00\x01", 7), (b"caf\xe9", 8)])
def test_binary_or_non_utf8_text_is_not_a_text_file(rec, name, junk, offset):
    path = rec / name
    path.write_bytes(b"# ok\n" + junk + b"\n" + path.read_bytes())
    with pytest.raises(TofmapError) as e:
        open_recording(rec).ground_truth  # the ground truth is read when first used
    assert str(e.value) == f"{path}: not a text file (binary or not UTF-8, first bad byte at offset {offset})"


# --- navdata clock going back -----------------------------------------------------
@pytest.mark.parametrize("lenient", [False, True])
def test_a_navdata_clock_going_back_is_refused_with_line_and_amount(rec, lenient):
    path = rec / "navdata.txt"
    lines = path.read_text().splitlines()
    fields = lines[50].split(":")
    fields[0] = f"{float(fields[0]) - 0.25:.6f}"
    lines[50] = ":".join(fields)
    back = float(lines[49].split(":")[0]) - float(fields[0])
    path.write_text("\n".join(lines) + "\n")
    err = error_of(read_navdata_text, path, lenient=lenient)
    assert err.line == 51 and err.field == "t"
    assert f"the clock goes back by {back:.6g} s" in str(err) and "on line 50" in str(err)


def test_a_tum_accelerometer_clock_going_back_is_refused(tmp_path):
    path = tmp_path / "accelerometer.txt"
    path.write_text("1.0 0 -9.8 0\n1.1 0 -9.8 0\n1.05 0 -9.8 0\n")
    assert error_of(read_tum_accelerometer, path, lenient=True).line == 3


# --- frame files ------------------------------------------------------------------
@pytest.mark.parametrize("content, message", [
    (b"t x y z\n1 2 3 4\n", "not an .npz frame file (it does not start like a zip archive)"),
    (None, "not an .npz frame file (File is not a zip file)"),
])
def test_a_frame_file_that_is_not_an_npz(rec, content, message):
    path = rec / "frames" / "000001.npz"
    path.write_bytes(content if content is not None else path.read_bytes()[:3000])
    err = error_of(open_recording(rec).frames.__getitem__, 1)
    assert str(err) == f"{path}, frame 1: {message}" and "pickle" not in str(err)


@pytest.mark.parametrize("array", ["confidence", "amplitude"])
def test_a_confidence_or_amplitude_of_the_wrong_shape(rec, array):
    xyz = np.full((171, 224, 3), 1.0)
    kw = {"confidence": np.full((171, 224), 0.5), "amplitude": np.full((171, 224), 9.0)}
    kw[array] = kw[array][:10]
    write_npz_frame(rec / "frames" / "000001.npz", xyz, **kw)
    err = error_of(open_recording(rec).frames.__getitem__, 1)
    assert f"'{array}' has shape (10, 224), expected (171, 224)" in str(err) and "000001.npz" in str(err)


def test_unknown_and_object_arrays_in_a_frame_file(rec):
    path = rec / "frames" / "000001.npz"
    np.savez(path, xyz=np.ones((171, 224, 3), np.float32), confidense=np.ones((171, 224)))
    assert "unknown array 'confidense' (did you mean 'confidence'?)" in str(
        error_of(open_recording(rec).frames.__getitem__, 1))
    np.savez(path, xyz=np.array([{"a": 1}], dtype=object))
    assert "array 'xyz' holds Python objects, not numbers" in str(error_of(open_recording(rec).frames.__getitem__, 1))


@pytest.mark.parametrize("kind", ["fifo", "folder"])
def test_a_frame_that_is_not_a_regular_file_is_refused_without_opening_it(rec, kind):
    path = rec / "frames" / "000001.npz"
    path.unlink()
    os.mkfifo(path) if kind == "fifo" else path.mkdir()
    err = error_of(open_recording(rec).frames.__getitem__, 1)  # a FIFO would block if opened
    want = "a FIFO" if kind == "fifo" else "a folder"
    assert str(err) == f"{path}, frame 1: is {want}, not a regular file; tofmap reads only regular files"


def test_a_fifo_recording_toml_is_refused(rec):
    (rec / "recording.toml").unlink()
    os.mkfifo(rec / "recording.toml")
    assert "is a FIFO, not a regular file" in str(error_of(open_recording, rec))


@pytest.mark.parametrize("name", ["../../etc/x.npz", "/etc/hostname", "link.npz"])
def test_frame_names_leaving_the_recording_are_refused(rec, tmp_path, name):
    outside = tmp_path / "outside.npz"
    shutil.copy(rec / "frames" / "000002.npz", outside)
    (rec / "frames" / "link.npz").symlink_to(outside)
    index = rec / "frames" / "frames.txt"
    index.write_text(index.read_text().replace("000002.npz", name))
    err = error_of(open_recording, rec)
    base = (rec / "frames").resolve()
    assert str(err) == (f"{index}, line 4: '{name}' leaves the folder {base} of frames.txt; tofmap only reads "
                        "files inside it")


# --- TUM depth PNGs ---------------------------------------------------------------
def tum_folder(folder: Path, n: int = 2) -> list[Path]:
    (folder / "depth").mkdir(parents=True)
    rng = np.random.default_rng(0)
    paths = []
    for k in range(n):
        paths.append(folder / "depth" / f"{k}.png")
        Image.fromarray(rng.integers(0, 20000, (12, 16)).astype(np.uint16)).save(paths[-1])
    (folder / "depth.txt").write_text("".join(f"{k}.0 depth/{k}.png\n" for k in range(n)))
    return paths


def test_a_truncated_png_is_an_error_naming_it(tmp_path):
    paths = tum_folder(tmp_path)
    data = paths[1].read_bytes()
    paths[1].write_bytes(data[:-12])  # all pixels there, the IEND chunk gone: open3d read it silently
    frames = TumDepthFrames(tmp_path)
    frames[0]
    err = error_of(frames.__getitem__, 1)
    assert str(err) == f"{paths[1]}, frame 1: truncated PNG: ends at byte {len(data) - 12} before its IEND chunk"
    paths[1].write_bytes(data[: len(data) // 2])
    assert "truncated PNG: chunk 'IDAT'" in str(error_of(frames.__getitem__, 1))


# --- property tests: any mutation is an error naming the file, or the exact good part --
@st.composite
def mutated(draw, data: bytes) -> bytes:
    """``data`` with byte flips, a truncation, random bytes inserted, or lines deleted or
    duplicated."""
    kind = draw(st.sampled_from(["flip", "truncate", "insert", "delete line", "duplicate line"]))
    if kind == "flip":
        out = bytearray(data)
        for _ in range(draw(st.integers(1, 3))):
            k = draw(st.integers(0, len(out) - 1))
            out[k] ^= draw(st.integers(1, 255))
        return bytes(out)
    if kind == "truncate":
        return data[: draw(st.integers(0, len(data) - 1))]
    if kind == "insert":
        k = draw(st.integers(0, len(data)))
        return data[:k] + draw(st.binary(min_size=1, max_size=8)) + data[k:]
    lines = data.split(b"\n")
    k = draw(st.integers(0, len(lines) - 1))
    return b"\n".join(lines[:k] + lines[k + 1:] if kind == "delete line" else lines[:k + 1] + lines[k:])


def assert_names(err: TofmapError, path: Path) -> None:
    assert err.path is not None and Path(err.path).name == path.name, str(err)


@pytest.fixture(scope="module")
def toml_bytes(simulated) -> bytes:
    return (simulated / "recording.toml").read_bytes()


@MUTATION
@given(data=st.data())
def test_mutated_recording_toml_is_refused_or_valid(rec, toml_bytes, data):
    blob = data.draw(mutated(toml_bytes))
    (rec / "recording.toml").write_bytes(blob)
    try:
        r = open_recording(rec)
    except TofmapError as err:
        assert_names(err, rec / "recording.toml")
        return
    assert r.meta == tomllib.loads(blob.decode("utf-8-sig"))
    cam = r.camera
    assert cam.fps > 0 and cam.width > 0 and cam.height > 0 and 0 <= cam.range_m[0] < cam.range_m[1]


@MUTATION
@given(data=st.data())
def test_mutated_frames_txt_is_refused_or_read_exactly(rec, simulated, data):
    index = rec / "frames" / "frames.txt"
    blob = data.draw(mutated((simulated / "frames" / "frames.txt").read_bytes()))
    index.write_bytes(blob)
    try:
        r = open_recording(rec)
    except TofmapError as err:  # frames.txt, or a file it lists
        assert Path(err.path).name == "frames.txt" or Path(err.path).name.encode() in blob, str(err)
        return
    rows = [ln.split() for ln in blob.decode("utf-8-sig").splitlines() if ln.strip() and not ln.startswith("#")]
    np.testing.assert_array_equal(r.frames.timestamps, [float(t) for t, _ in rows])
    assert r.frames.names == [n for _, n in rows]
    for i in range(len(r.frames)):
        try:
            r.frames[i]
        except TofmapError as err:
            assert Path(err.path).name == rows[err.frame][1]  # frame i, or frame 0 for the shape


@pytest.fixture(scope="module")
def small_frame(tmp_path_factory) -> tuple[bytes, dict]:
    path = tmp_path_factory.mktemp("npz") / "frame.npz"
    rng = np.random.default_rng(1)
    xyz = rng.uniform(0.5, 3.0, (6, 8, 3)).astype(np.float32)
    write_npz_frame(path, xyz, confidence=rng.uniform(0, 1, (6, 8)), amplitude=rng.uniform(0, 500, (6, 8)))
    from tofmap.read.frames_npz import NpzFrames

    (path.parent / "frames.txt").write_text("1.0 frame.npz\n")
    f = NpzFrames(path.parent)[0]
    return path.read_bytes(), {"xyz": f.xyz, "confidence": f.confidence, "amplitude": f.amplitude}


@MUTATION
@given(data=st.data())
def test_mutated_npz_frame_is_refused_or_read_exactly(tmp_path, small_frame, data):
    from tofmap.read.frames_npz import NpzFrames

    good, arrays = small_frame
    (tmp_path / "frames.txt").write_text("1.0 frame.npz\n")
    (tmp_path / "frame.npz").write_bytes(data.draw(mutated(good)))
    try:
        f = NpzFrames(tmp_path)[0]
    except TofmapError as err:
        assert_names(err, tmp_path / "frame.npz")
        return
    for name, want in arrays.items():
        np.testing.assert_array_equal(getattr(f, name), want)


@pytest.fixture(scope="module")
def small_png(tmp_path_factory) -> tuple[Path, bytes, np.ndarray]:
    folder = tmp_path_factory.mktemp("png")
    tum_folder(folder, n=1)
    path = folder / "depth" / "0.png"
    return folder, path.read_bytes(), np.asarray(Image.open(io.BytesIO(path.read_bytes())))


@MUTATION
@given(data=st.data())
def test_mutated_png_is_refused_or_read_exactly(small_png, data):
    folder, good, depth = small_png
    path = folder / "depth" / "0.png"
    path.write_bytes(data.draw(mutated(good)))
    try:
        f = TumDepthFrames(folder)[0]
    except TofmapError as err:
        assert_names(err, path)
        return
    z = depth / 5000.0
    np.testing.assert_allclose(f.xyz[..., 2], np.where(depth == 0, np.nan, z), rtol=1e-6)


def test_a_named_file_that_is_a_folder_names_the_key(rec):
    toml = rec / "recording.toml"
    toml.write_text(toml.read_text() + '\n[navdata]\nfile = "frames"\n')
    assert str(error_of(open_recording, rec)) == \
        f"{toml}: [navdata] file 'frames' is not a regular file (a folder, FIFO or device)"
