"""npy-stack frames: round trip, memory mapping, errors."""
from __future__ import annotations

import numpy as np
import pytest

from tofmap.errors import TofmapError
from tofmap.read.frames_stack import NpyStackFrames, write_npy_stack


def stack(n=4, h=6, w=5):
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-1, 1, (n, h, w, 3)).astype(np.float32)
    xyz[..., 2] = 2.0 + np.arange(n)[:, None, None]
    xyz[1, 0, 0] = np.nan
    xyz[2, 1, 1, 2] = 0.0  # Z = 0 is invalid too
    return xyz


def test_round_trip(tmp_path):
    xyz = stack()
    conf = np.full(xyz.shape[:3], 0.25)
    amp = np.full(xyz.shape[:3], 300.0)
    t = 10.0 + 0.2 * np.arange(4)
    write_npy_stack(tmp_path, t, xyz, confidence=conf, amplitude=amp)
    src = NpyStackFrames(tmp_path)
    assert len(src) == 4 and src.format_name == "npy-stack"
    np.testing.assert_allclose(src.timestamps, t)
    f = src[3]
    assert f.index == 3 and f.t == pytest.approx(10.6) and f.shape == (6, 5) and f.xyz.dtype == np.float32
    np.testing.assert_array_equal(f.xyz, xyz[3])
    assert f.confidence[0, 0] == pytest.approx(0.25) and f.amplitude[0, 0] == 300.0
    assert np.isnan(src[1].xyz[0, 0]).all() and not src[2].valid[1, 1] and src[2].valid.sum() == 29


def test_frames_are_memory_mapped(tmp_path):
    write_npy_stack(tmp_path, np.arange(4.0), stack())
    src = NpyStackFrames(tmp_path)
    assert isinstance(src.xyz, np.memmap) and src.confidence is None and src.amplitude is None
    f = src[0]
    assert not isinstance(f.xyz, np.memmap)  # a frame is an in-memory copy
    f.xyz[:] = 0
    assert src[0].xyz[0, 0, 2] == 2.0


def test_plain_timestamp_list_and_comments(tmp_path):
    write_npy_stack(tmp_path, np.arange(4.0), stack())
    (tmp_path / "frames.txt").write_text("# t\n1.0\n\n2.0\n3.5\n4.0\n")
    np.testing.assert_allclose(NpyStackFrames(tmp_path).timestamps, [1, 2, 3.5, 4])


def test_count_mismatch_names_the_file(tmp_path):
    write_npy_stack(tmp_path, np.arange(4.0), stack())
    (tmp_path / "frames.txt").write_text("1.0\n2.0\n3.0\n")
    with pytest.raises(TofmapError, match="holds 4 frames but frames.txt lists 3") as e:
        NpyStackFrames(tmp_path)
    assert e.value.path.endswith("frames.npy")


@pytest.mark.parametrize("text, match", [
    ("1.0 0\n2.0 5\n3.0 2\n4.0 3\n", "frame index '5' should be 1"),
    ("1.0\nabc\n3.0\n4.0\n", "'abc' is not a number"),
    ("2.0\n1.0\n3.0\n4.0\n", "not increasing"),
])
def test_bad_index(tmp_path, text, match):
    write_npy_stack(tmp_path, np.arange(4.0), stack())
    (tmp_path / "frames.txt").write_text(text)
    with pytest.raises(TofmapError, match=match):
        NpyStackFrames(tmp_path)


def test_bad_arrays(tmp_path):
    write_npy_stack(tmp_path, np.arange(4.0), stack())
    np.save(tmp_path / "confidence.npy", np.zeros((4, 2, 2), np.float32))
    with pytest.raises(TofmapError, match="confidence.npy: has shape"):
        NpyStackFrames(tmp_path)
    np.save(tmp_path / "frames.npy", np.zeros((4, 6, 5), np.float32))
    with pytest.raises(TofmapError, match="expected a float \\(N, H, W, 3\\) array"):
        NpyStackFrames(tmp_path)
    (tmp_path / "frames.npy").write_bytes(b"garbage")
    with pytest.raises(TofmapError, match="cannot open as a .npy array"):
        NpyStackFrames(tmp_path)
