"""What reading frames from a ROS bag costs against reading the same frames from a
tofmap folder, measured in the same run (best of N): opening (the bag's stamps are
indexed from every message) and reading every frame in order. Target: < 1.2× the folder.

The recording: ``--frames`` frames (default 1,000) cycled from 20 simulated ones
(224 × 171, confidence and amplitude), as a folder of .npz frames and as a ROS1 bag, a
ROS2 MCAP bag and a ROS2 sqlite3 bag of PointCloud2 (x y z, confidence, intensity:
float32, ~0.77 MB a frame), and a ROS1 bag of 32FC1 depth images with CameraInfo.
    python benchmarks/read_bag.py [--frames 1000] [--repeat 2]
"""
from __future__ import annotations

import argparse
import shutil
import tempfile
import types
from pathlib import Path

import numpy as np

from parse_navdata import best_of  # benchmarks/ is the script's folder
from tofmap.read.frames_npz import NpzFrames, write_frame_index
from tofmap.read.recording import open_recording
from tofmap.read.rosbag import open_rosbag
from tofmap.sim import simulate
from tofmap.sim.rosbag import write_rosbag


def read_all(frames) -> int:
    return sum(int(frames[i].valid.sum()) for i in range(len(frames)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="tofmap-bench-bag-"))
    try:
        sim = simulate("workspace", work / "sim", seed=1, frames=20, still_s=1.0)
        folder = work / "folder"
        (folder / "frames").mkdir(parents=True)
        names = []
        for k in range(args.frames):
            names.append(f"{k:06d}.npz")
            shutil.copy(sim / "frames" / f"{k % 20:06d}.npz", folder / "frames" / names[-1])
        write_frame_index(folder / "frames", 1.7e9 + np.arange(args.frames) / 5.0, names)
        shutil.copy(sim / "recording.toml", folder / "recording.toml")
        rec = open_recording(folder)
        source = types.SimpleNamespace(path=folder, frames=rec.frames, navdata=None, ground_truth=None,
                                       camera=rec.camera)
        bags = {"ROS1 .bag, PointCloud2": write_rosbag(source, work / "cloud.bag"),
                "ROS2 MCAP, PointCloud2": write_rosbag(source, work / "mcap", ros=2, storage="mcap"),
                "ROS2 sqlite3, PointCloud2": write_rosbag(source, work / "db3", ros=2),
                "ROS1 .bag, 32FC1 depth images": write_rosbag(source, work / "depth.bag", frames_as="depth")}
        size_mb = (work / "cloud.bag").stat().st_size / 2 ** 20
        print(f"{args.frames} frames 224 × 171; ROS1 PointCloud2 bag {size_mb:.0f} MB")
        plain = best_of(lambda: read_all(NpzFrames(folder / "frames")), args.repeat)
        print(f"{'tofmap folder (.npz frames)':34s} {plain:7.2f} s   ({args.frames / plain:6.1f} frames/s)")
        for what, bag in bags.items():
            t = best_of(lambda: read_all(open_rosbag(bag).frames), args.repeat)
            print(f"{what:34s} {t:7.2f} s   ({args.frames / t:6.1f} frames/s)   ratio {t / plain:5.2f}")
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
