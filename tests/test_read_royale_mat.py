"""The study's Royale MATLAB frames (pt_cloud_data cells of DepthData structs, N_Frames,
pico_times) in MATLAB v5 and v7.3: the exact layout written, read back exactly, empty
cells and repeated stamps reported, streaming, detection, bad files, real TUM geometry."""
from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import scipy.io

from shared_data import SHARED
from tofmap.cli import main as cli_main
from tofmap.errors import TofmapError
from tofmap.read import frames_mat73
from tofmap.read.frames_mat import MatFrames, RoyaleMatFrames, open_mat_frames
from tofmap.read.frames_mat73 import Mat73RoyaleFrames
from tofmap.read.recording import open_recording
from tofmap.read.royale_depthdata import retime_repeats
from tofmap.sim.royale_mat import study_cells, write_royale_mat

DEMO = Path(__file__).resolve().parents[1] / "data" / "demo"
FR1 = SHARED / "tum_fr1_xyz_a"
VERSIONS = ("v5", "v7.3")
N = 6
TIMEOUTS, REPEATS = (2,), (4,)   # cell 2 empty (pt_cloud_data{3}); frame 4 (cell 5) repeats frame 3's stamp


@pytest.fixture(scope="module")
def demo():
    rec = open_recording(DEMO)
    return [rec.frames[i] for i in range(N)], rec.navdata.t


@pytest.fixture(scope="module")
def study(demo, tmp_path_factory):
    """The demo's first frames saved the study's way, both versions: {version: path}."""
    frames, nav_t = demo
    cells, pico = study_cells(frames, nav_t, timeouts=TIMEOUTS, repeats=REPEATS)
    folder = tmp_path_factory.mktemp("study")
    return {v: write_royale_mat(folder / f"study_{v}.mat", cells, pico, v) for v in VERSIONS}


def same_points(a: np.ndarray, b: np.ndarray) -> bool:
    return np.array_equal(np.isnan(a), np.isnan(b)) and np.array_equal(a[~np.isnan(a)], b[~np.isnan(b)])


def test_v5_file_is_the_study_layout(study, demo):
    m = scipy.io.loadmat(study["v5"])
    cells = m["pt_cloud_data"]
    assert cells.dtype == object and cells.shape == (1, N + 1) and m["N_Frames"][0, 0] == N + 1
    assert cells[0, 2].size == 0                          # the timed-out grab
    s = cells[0, 0][0, 0]
    assert cells[0, 0].dtype.names == ("x", "y", "z", "noise", "grayValue", "depthConfidence", "timeStamp",
                                       "width", "height", "exposureTimes")
    assert s["z"].shape == (171, 224) and s["z"].dtype == np.float32
    assert s["grayValue"].dtype == np.uint16 and s["depthConfidence"].dtype == np.uint8
    assert (s["depthConfidence"] == 0).sum() == (~demo[0][0].valid).sum()
    assert s["timeStamp"][0, 0] == round(demo[0][0].t * 1e6) and (s["width"][0, 0], s["height"][0, 0]) == (224, 171)
    pico = m["pico_times"]
    assert pico.shape == (N + 1, 2) and pico[2].tolist() == [0.0, 0.0]
    assert pico[5, 0] == pytest.approx(pico[4, 0] + 0.2)  # the study's +0.2 s patch of the repeated stamp
    nav_t = demo[1]
    assert nav_t[int(pico[0, 1]) - 1] == pytest.approx(demo[0][0].t, abs=0.003)  # 1-based matched navdata index


def test_v73_file_is_what_matlab_writes(study):
    path = study["v7.3"]
    head = path.read_bytes()[:128]
    assert head.startswith(b"MATLAB 7.3 MAT-file") and head[124:] == b"\x00\x02IM"
    with h5py.File(path, "r") as f:
        assert f.userblock_size == 512
        cells = f["pt_cloud_data"]
        assert cells.attrs["MATLAB_class"] == b"cell" and cells.shape == (N + 1, 1)  # 1 × N, reversed
        struct = f[cells[0, 0]]
        assert struct.attrs["MATLAB_class"] == b"struct" and struct.name.startswith("/#refs#/")
        fields = [b"".join(c).decode() for c in struct.attrs["MATLAB_fields"]]
        assert fields[:3] == ["x", "y", "z"] and "timeStamp" in fields
        assert struct["z"].shape == (224, 171) and struct["z"].attrs["MATLAB_class"] == b"single"
        assert struct["timeStamp"].attrs["MATLAB_class"] == b"uint64"
        empty = f[cells[2, 0]]
        assert empty.attrs["MATLAB_empty"] == 1 and empty[()].tolist() == [0, 0]
        assert f["pico_times"].shape == (2, N + 1) and f["N_Frames"][0, 0] == N + 1


@pytest.mark.parametrize("version", VERSIONS)
def test_frames_read_back_exactly(study, demo, version):
    frames, _ = demo
    src = open_mat_frames(study[version])
    assert isinstance(src, RoyaleMatFrames if version == "v5" else Mat73RoyaleFrames)
    assert len(src) == N and src.cells == [0, 1, 3, 4, 5, 6]
    for i, f in enumerate(frames):
        got = src[i]
        assert got.xyz.dtype == np.float32 and same_points(got.xyz, f.xyz), i
        assert got.confidence is not None and np.array_equal(got.confidence == 0, ~f.valid)
    t = np.array([f.t for f in frames])
    np.testing.assert_allclose(np.delete(src.timestamps, 4), np.delete(t, 4), atol=1e-6)  # µs stamps
    period = np.median(np.diff(np.round(t * 1e6) * 1e-6))
    assert src.timestamps[4] == pytest.approx(src.timestamps[3] + period)
    assert src.report.count("frames", "empty cells skipped") == 1
    assert src.report.count("frames", "repeated timeStamps re-timed") == 1
    lines = "\n".join(src.report.lines())
    assert "pt_cloud_data{3}" in lines and "frame 4 (pt_cloud_data{6})" in lines
    assert src.pico_times.shape == (N + 1, 2)


def test_retime_rule():
    t, rep = retime_repeats(np.array([0.0, 0.2, 0.4, 0.6, 0.6, 0.6, 1.4]))
    np.testing.assert_allclose(t, [0.0, 0.2, 0.4, 0.6, 0.8, 1.0, 1.4])  # one median period each
    assert rep.tolist() == [4, 5]
    t, _ = retime_repeats(np.array([0.0, 0.2, 0.4, 0.4, 0.5]))
    np.testing.assert_allclose(t, [0.0, 0.2, 0.4, 0.45, 0.5])          # closer: the next frame comes sooner
    t, _ = retime_repeats(np.array([0.0, 0.2, 0.4, 0.4]))
    np.testing.assert_allclose(t, [0.0, 0.2, 0.4, 0.6])                # a run at the end
    np.testing.assert_array_equal(retime_repeats(np.array([1.0, 2.0]))[0], [1.0, 2.0])


def test_v73_streams_one_frame_at_a_time(study, monkeypatch):
    read = []
    real = frames_mat73.read_matlab_array
    monkeypatch.setattr(frames_mat73, "read_matlab_array", lambda ds: (read.append(ds.name), real(ds))[1])
    src = open_mat_frames(study["v7.3"])
    opened = [n.rsplit("/", 1)[-1] for n in read]
    assert set(opened) <= {"timeStamp", "width", "height", "N_Frames", "pico_times"}  # no pixel read on opening
    read.clear()
    src[3]
    assert {n.rsplit("/", 1)[0] for n in read} == {src._names[3][0]}             # only frame 3's struct
    assert sorted(n.rsplit("/", 1)[-1] for n in read) == ["depthConfidence", "grayValue", "x", "y", "z"]
    again = pickle.loads(pickle.dumps(src))                                      # a worker process reopens it
    assert same_points(again[2].xyz, src[2].xyz)


@pytest.mark.parametrize("version", VERSIONS)
def test_pico_times_and_n_frames_are_checked(demo, tmp_path, version):
    frames, nav_t = demo
    cells, pico = study_cells(frames[:3], nav_t)
    relative = pico.copy()
    relative[:, 0] -= relative[0, 0]               # pico_times counted from the first frame: agrees
    src = open_mat_frames(write_royale_mat(tmp_path / "a.mat", cells, relative, version))
    assert src.report.lines() == []
    pico[2, 0] += 0.05
    src = open_mat_frames(write_royale_mat(tmp_path / "b.mat", cells + [None], np.vstack([pico, [0, 0]]), version))
    assert src.report.count("frames", "frames whose pico_times differ from timeStamp") == 1
    assert src.report.count("frames", "empty cells skipped") == 1
    src = open_mat_frames(write_royale_mat(tmp_path / "c.mat", cells, pico[:2], version))
    assert "pico_times not checked (it is 2×2, expected 3×2)" in src.report.lines()[0]


def bad_file(demo, tmp_path, version, change, n=3):
    """A study file whose cell 1 (pt_cloud_data{2}) is changed by ``change(cell)``."""
    frames, nav_t = demo
    cells, pico = study_cells(frames[:n], nav_t)
    cells[1] = change(cells[1])
    return write_royale_mat(tmp_path / f"bad_{version}.mat", cells, pico, version)


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("change, message", [
    (lambda c: np.ones((171, 224)), r"pt_cloud_data\{2\} is a 171×224 double array, not a DepthData struct"),
    (lambda c: {k: v for k, v in c.items() if k != "timeStamp"},
     r"pt_cloud_data\{2\} is a struct without field\(s\) timeStamp \(it has depthConfidence, "),
    (lambda c: {**c, "y": c["y"][:170]}, r"pt_cloud_data\{2\}.y is 170×224, expected 171×224 like z"),
    (lambda c: {**c, **{k: c[k][:, :200] for k in ("x", "y", "z", "noise", "grayValue", "depthConfidence")},
                "width": np.array([[200]], np.uint16)},
     r"pt_cloud_data\{2\} is 171×200, expected 171×224 like the first"),
    (lambda c: {**c, "width": np.array([[171]], np.uint16)}, r"pt_cloud_data\{2\}.width is 171 but z is 171×224"),
    (lambda c: {**c, "timeStamp": np.array([[10]], np.uint64)}, r"pt_cloud_data\{2\}.timeStamp goes back by"),
])
def test_bad_cells_name_file_and_frame(demo, tmp_path, version, change, message):
    path = bad_file(demo, tmp_path, version, change)
    with pytest.raises(TofmapError, match=message) as e:
        open_mat_frames(path)
    assert e.value.path == str(path) and e.value.frame == 1
    assert str(e.value).startswith(f"{path}, frame 1")


def test_bad_v73_files(demo, study, tmp_path):
    cut = tmp_path / "cut.mat"
    cut.write_bytes(study["v7.3"].read_bytes()[:200_000])
    with pytest.raises(TofmapError, match="not a readable MATLAB v7.3 \\(HDF5\\) file: .*truncated") as e:
        open_recording(cut)
    assert e.value.path == str(cut)
    other = tmp_path / "other.mat"
    with h5py.File(other, "w", userblock_size=512) as f:
        f["X"] = np.ones((224, 171))
    with pytest.raises(TofmapError, match="no variable pt_cloud_data \\(found X\\)"):
        open_mat_frames(other)
    with h5py.File(other, "w") as f:
        f["pt_cloud_data"] = np.ones((3, 1))
    with pytest.raises(TofmapError, match="pt_cloud_data is a non-cell variable, expected a 1 × N cell array"):
        open_mat_frames(other)


@pytest.mark.parametrize("version", VERSIONS)
def test_study_folder_and_file_are_recordings(study, tmp_path, version, capsys):
    folder = tmp_path / version
    folder.mkdir()
    for name in ("navdata.txt", "recording.toml"):
        shutil.copy(DEMO / name, folder / name)
    shutil.copy(study[version], folder / "flight.mat")
    for path in (folder, folder / "flight.mat"):
        rec = open_recording(path)
        assert rec.format == "mat" and len(rec.frames) == N and rec.navdata is not None
        assert rec.report.count("frames", "empty cells skipped") == 1
        assert rec.report.count("frames", "repeated timeStamps re-timed") == 1
    cli_main(["info", str(folder)])
    out = capsys.readouterr().out
    assert f"MATLAB {version}" in out and "times    from the DepthData timeStamp (µs, camera clock)" in out
    assert "frames: 1 empty cells skipped (the grab timed out) at pt_cloud_data{3}" in out


def test_xyz_file_as_a_recording_path(tmp_path):
    z = np.full((171, 224), 2.0)
    scipy.io.savemat(tmp_path / "one.mat", {"X": z * 0, "Y": z * 0, "Z": z, "t": 5.0})
    rec = open_recording(tmp_path / "one.mat")
    assert isinstance(rec.frames, MatFrames) and rec.frames.timestamps.tolist() == [5.0]


def test_rrf_gets_one_line(tmp_path, capsys):
    rrf = tmp_path / "rec" / "flight.rrf"
    rrf.parent.mkdir()
    rrf.write_bytes(b"\0" * 64)
    (tmp_path / "rec" / "navdata.txt").write_text((DEMO / "navdata.txt").read_text()[:2000])
    for path in (rrf, rrf.parent):
        with pytest.raises(TofmapError, match="needs pmd's Royale SDK .*getData\\(\\) .*'pt_cloud_data'") as e:
            open_recording(path)
        assert e.value.path == str(rrf)
    with pytest.raises(SystemExit) as e:
        cli_main(["info", str(rrf)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.count("\n") == 1 and err.startswith(f"tofmap: error: {rrf}: a Royale")


@pytest.mark.skipif(not (FR1 / "depth.txt").exists(), reason="../shared/data/tum_fr1_xyz_a not present")
@pytest.mark.parametrize("version", VERSIONS)
def test_real_tum_depth_carried_exactly(tmp_path, version):
    """Real geometry: TUM fr1_xyz depth frames (resampled to the Pico Flexx's 224 × 171)
    saved in the study's layout read back point for point, at their own times."""
    from tofmap.read.tum_rgbd import TumDepthFrames

    tum = TumDepthFrames(FR1, stride=50, resize_to=(224, 171))
    frames = [tum[i] for i in range(4)]
    cells, pico = study_cells(frames, precision="double")
    src = open_mat_frames(write_royale_mat(tmp_path / "tum.mat", cells, pico, version))
    assert len(src) == 4 and src.report.lines() == []
    np.testing.assert_allclose(src.timestamps, [f.t for f in frames], atol=1e-6)
    for got, f in zip(src, frames):
        assert f.valid.sum() > 10_000 and same_points(got.xyz, f.xyz)
