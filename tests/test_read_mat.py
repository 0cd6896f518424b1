"""MATLAB .mat frames (Royale MATLAB wrapper layout): per-frame files, stacks, errors."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.io

from tofmap.errors import TofmapError
from tofmap.read import frames_mat
from tofmap.read.frames_mat import MatFrames

H, W = 171, 224


def plane(z=2.0, n=None):
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    X, Y, Z = (u - W / 2) * 0.01 * z, (v - H / 2) * 0.01 * z, np.full((H, W), z)
    Z[0, 0] = 0.0  # invalid pixel
    if n is None:
        return X, Y, Z
    return tuple(np.repeat(a[..., None], n, axis=2) + np.arange(n) * (k == 2) for k, a in enumerate((X, Y, Z)))


def write_frames(folder: Path, n=3, **extra):
    for k in range(n):
        X, Y, Z = plane(2.0 + k)
        scipy.io.savemat(folder / f"frame{k:03d}.mat", {"X": X, "Y": Y, "Z": Z, "t": 100.0 + 0.2 * k,
                                                         "confidence": np.full((H, W), 255, np.uint8), **extra})


def count_loads(monkeypatch):
    opened = []
    real = scipy.io.loadmat
    monkeypatch.setattr(frames_mat.sio, "loadmat",
                        lambda p, *a, **k: (opened.append(Path(p).name), real(p, *a, **k))[1])
    return opened


def test_per_frame_files(tmp_path, monkeypatch):
    write_frames(tmp_path, grayValue=np.full((H, W), 77.0))
    src = MatFrames(tmp_path)
    assert len(src) == 3 and src.expected_shape == (H, W)
    np.testing.assert_allclose(src.timestamps, [100.0, 100.2, 100.4])
    opened = count_loads(monkeypatch)
    f = src[2]
    assert opened == ["frame002.mat"]  # one file a frame, shape known from the header
    assert f.shape == (H, W) and f.xyz.dtype == np.float32 and f.t == pytest.approx(100.4)
    assert np.isnan(f.xyz[0, 0]).all() and f.valid.sum() == H * W - 1
    np.testing.assert_allclose(f.xyz[5, 7], [(7 - W / 2) * 0.04, (5 - H / 2) * 0.04, 4.0], rtol=1e-6)
    assert f.confidence.max() == 1.0 and f.amplitude[3, 3] == 77.0


def test_frames_txt_gives_the_times(tmp_path):
    for k in range(2):
        X, Y, Z = plane()
        scipy.io.savemat(tmp_path / f"f{k}.mat", {"X": X, "Y": Y, "Z": Z})
    (tmp_path / "frames.txt").write_text("# t file\n5.0 f1.mat\n6.0 f0.mat\n")
    src = MatFrames(tmp_path)
    assert src.timestamps.tolist() == [5.0, 6.0] and src.describe(0).endswith("f1.mat")
    assert src[1].xyz[10, 10, 2] == 2.0


def test_stack_in_one_file_loaded_once(tmp_path, monkeypatch):
    X, Y, Z = plane(n=4)
    conf = np.full((H, W, 4), 128.0)  # MATLAB doubles holding Royale's 0-255 confidence
    scipy.io.savemat(tmp_path / "rec.mat", {"X": X, "Y": Y, "Z": Z, "timestamps": np.arange(4) * 0.2,
                                            "confidence": conf})
    src = MatFrames(tmp_path)
    assert len(src) == 4
    opened = count_loads(monkeypatch)
    frames = list(src)
    assert opened == ["rec.mat"]
    assert [f.xyz[50, 50, 2] for f in frames] == [2.0, 3.0, 4.0, 5.0]
    assert frames[3].t == pytest.approx(0.6) and frames[0].confidence[0, 0] == pytest.approx(128 / 255)


def test_missing_variable_names_file_and_frame(tmp_path):
    write_frames(tmp_path)
    X, Y, _ = plane()
    scipy.io.savemat(tmp_path / "frame001.mat", {"X": X, "Y": Y, "t": 100.2})
    with pytest.raises(TofmapError, match="missing variable\\(s\\) Z") as e:
        MatFrames(tmp_path)
    assert e.value.frame == 1 and "frame001.mat" in e.value.path


def test_wrong_shape_frame_names_the_frame(tmp_path):
    write_frames(tmp_path)
    scipy.io.savemat(tmp_path / "frame002.mat", {"X": np.ones((10, 10)), "Y": np.ones((10, 10)),
                                                 "Z": np.ones((10, 10)), "t": 100.4})
    with pytest.raises(TofmapError, match="expected 171×224 like the first frame") as e:
        MatFrames(tmp_path)
    assert e.value.frame == 2 and "frame002.mat" in e.value.path


def test_mismatched_confidence_shape(tmp_path):
    write_frames(tmp_path, n=1, amplitude=np.ones((3, 3)))
    with pytest.raises(TofmapError, match="'amplitude' has shape \\(3, 3\\)"):
        MatFrames(tmp_path)


def test_timestamps_required(tmp_path):
    X, Y, Z = plane()
    scipy.io.savemat(tmp_path / "a.mat", {"X": X, "Y": Y, "Z": Z})
    with pytest.raises(TofmapError, match="no timestamp variable \\(t, time, timestamp, timestamps\\)"):
        MatFrames(tmp_path)
    X, Y, Z = plane(n=3)
    scipy.io.savemat(tmp_path / "a.mat", {"X": X, "Y": Y, "Z": Z, "time": [1.0, 2.0]})
    with pytest.raises(TofmapError, match="'time' holds 2 timestamps for 3 frame"):
        MatFrames(tmp_path)


def test_v73_file_is_refused_with_advice(tmp_path):
    header = b"MATLAB 7.3 MAT-file, Platform: GLNXA64, Created on: Mon Jan  1 00:00:00 2024 HDF5 schema 1.00 ."
    (tmp_path / "rec.mat").write_bytes(header.ljust(116, b" ") + b"\0" * 8 + b"\x00\x02IM" + b"\x89HDF\r\n" * 100)
    with pytest.raises(TofmapError, match="v7.3 \\(HDF5\\) .mat files are not supported; re-save") as e:
        MatFrames(tmp_path)
    assert "rec.mat" in e.value.path


def test_not_a_mat_file(tmp_path):
    (tmp_path / "rec.mat").write_bytes(b"hello" * 50)
    with pytest.raises(TofmapError, match="not a readable MATLAB v5 .mat file"):
        MatFrames(tmp_path)
    (tmp_path / "rec.mat").unlink()
    with pytest.raises(TofmapError, match="no .mat files"):
        MatFrames(tmp_path)
