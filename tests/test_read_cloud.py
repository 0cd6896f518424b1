"""Point-cloud frames (.ply / .pcd listed in frames.txt)."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from tofmap.errors import TofmapError
from tofmap.read.frames_cloud import CloudFrames
from tofmap.read.frames_npz import write_frame_index


def write_cloud(path, points):
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    assert o3d.io.write_point_cloud(str(path), cloud)


def test_ply_and_pcd_round_trip(tmp_path):
    pts = np.random.default_rng(1).uniform(0.5, 3.0, (50, 3))
    write_cloud(tmp_path / "a.ply", pts)
    write_cloud(tmp_path / "b.pcd", pts[:20])
    write_frame_index(tmp_path, np.array([1.0, 1.2]), ["a.ply", "b.pcd"])
    src = CloudFrames(tmp_path)
    a, b = src[0], src[1]
    assert not a.organised and a.xyz.shape == (50, 1, 3) and a.xyz.dtype == np.float32
    np.testing.assert_allclose(a.points(), pts, atol=1e-6)
    assert b.xyz.shape == (20, 1, 3) and b.t == pytest.approx(1.2) and b.confidence is None


def test_non_finite_points_are_dropped(tmp_path):
    (tmp_path / "a.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                    "property float z\nend_header\n0 0 1\nnan 0 1\n1 1 2\n")
    write_frame_index(tmp_path, np.array([1.0]), ["a.ply"])
    np.testing.assert_allclose(CloudFrames(tmp_path)[0].xyz[:, 0], [[0, 0, 1], [1, 1, 2]])


def test_empty_and_unreadable_clouds_name_the_frame(tmp_path):
    write_cloud(tmp_path / "a.ply", np.ones((3, 3)))
    (tmp_path / "empty.ply").write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\n"
                                        "property float y\nproperty float z\nend_header\n")
    (tmp_path / "junk.pcd").write_bytes(b"\x00not a point cloud")
    write_frame_index(tmp_path, np.array([1.0, 2.0, 3.0, 4.0]), ["a.ply", "empty.ply", "junk.pcd", "gone.ply"])
    src = CloudFrames(tmp_path)
    assert len(src[0].points()) == 3
    for i, name, match in [(1, "empty.ply", "empty or unreadable"), (2, "junk.pcd", "not a PCD file"),
                           (3, "gone.ply", "not found")]:
        with pytest.raises(TofmapError, match=match) as e:
            src[i]
        assert e.value.frame == i and e.value.path.endswith(name)


def test_other_suffix_is_refused(tmp_path):
    write_frame_index(tmp_path, np.array([1.0]), ["a.obj"])
    with pytest.raises(TofmapError, match="not a .ply or .pcd file"):
        CloudFrames(tmp_path)


def test_big_endian_ply_with_a_face_element(tmp_path):
    """binary_big_endian, an extra vertex property and a list element after the vertices."""
    pts = np.random.default_rng(2).uniform(0.5, 3.0, (5, 3))
    rows = np.zeros(5, dtype=[("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("intensity", ">u2")])
    rows["x"], rows["y"], rows["z"] = pts.T
    face = (bytes([3]) + np.array([0, 1, 2], ">i4").tobytes()) * 2
    header = (b"ply\nformat binary_big_endian 1.0\ncomment two faces\nelement vertex 5\nproperty double x\n"
              b"property double y\nproperty double z\nproperty ushort intensity\nelement face 2\n"
              b"property list uchar int vertex_indices\nend_header\n")
    (tmp_path / "a.ply").write_bytes(header + rows.tobytes() + face)
    (tmp_path / "b.ply").write_bytes(header + rows.tobytes() + face[:1])
    write_frame_index(tmp_path, np.array([1.0, 2.0]), ["a.ply", "b.ply"])
    src = CloudFrames(tmp_path)
    np.testing.assert_allclose(src[0].points(), pts, atol=1e-6)
    with pytest.raises(TofmapError, match="cut short: the file ends within the 2 'face' elements"):
        src[1]


@pytest.mark.parametrize("properties, match", [
    ("property int x\nproperty int y\nproperty int z\n", "no float x, y and z properties"),
    ("property float x\nproperty float y\n", "no float x, y and z properties"),
    ("property float x\nproperty float y\nproperty float z\nproperty list uchar\n", "not a readable PLY header"),
])
def test_ply_headers_without_float_xyz_are_refused(tmp_path, properties, match):
    (tmp_path / "a.ply").write_text(f"ply\nformat ascii 1.0\nelement vertex 1\n{properties}end_header\n1 2 3\n")
    write_frame_index(tmp_path, np.array([1.0]), ["a.ply"])
    with pytest.raises(TofmapError, match=match) as e:
        CloudFrames(tmp_path)[0]
    assert e.value.frame == 0


def test_ascii_ply_with_several_vertices_a_line(tmp_path):
    header = ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
              "end_header\n")
    (tmp_path / "a.ply").write_text(header + "1 2 3 4 5 6 7 8 9\n")
    (tmp_path / "b.ply").write_text(header + "1 2 3 4 5 6 7 8\n")
    write_frame_index(tmp_path, np.array([1.0, 2.0]), ["a.ply", "b.ply"])
    src = CloudFrames(tmp_path)
    np.testing.assert_allclose(src[0].points(), np.arange(1, 10).reshape(3, 3))
    with pytest.raises(TofmapError, match="announces 3 vertices, the file holds 2"):
        src[1]
