"""Write a tofmap recording (e.g. a simulated one) into a ROS1 or ROS2 bag with rosbags'
own writers, in the layout ROS drivers publish (docs/recording.md, "ROS bags"):

- frames as ``sensor_msgs/PointCloud2`` (organised H × W, float32 x y z in the camera
  frame C, NaN where invalid, float32 ``confidence`` in [0, 1] and ``intensity`` = the
  amplitude) or as 32FC1 depth ``sensor_msgs/Image`` (metres) with
  ``sensor_msgs/CameraInfo`` (pinhole K, D zero unless given);
- navdata as ``ardrone_autonomy/Navdata`` (its definition in the connection; roll
  pitch yaw → rotX rotY rotZ deg, ax ay az g, vx vy vz mm/s, altitude → altd mm rounded
  to an integer, state; float32, as the message has them) and ``sensor_msgs/Imu``
  (gx gy gz rad/s, ax ay az m/s², float64);
- ground truth as ``geometry_msgs/PoseStamped``.
Every message's bag time is its header.stamp.
"""
from __future__ import annotations

import heapq
import shutil
from pathlib import Path
from typing import Iterator

import numpy as np

from tofmap.errors import TofmapError
from tofmap.read.recording import Recording
from tofmap.read.rosbag import NAVDATA, NAVDATA_MSG
from tofmap.trajectory import Trajectory

DEFAULT_TOPICS = {"frames": "/pico_flexx/points", "depth": "/pico_flexx/image_depth",
                  "camera_info": "/pico_flexx/camera_info", "navdata": "/ardrone/navdata", "imu": "/ardrone/imu",
                  "ground_truth": "/groundtruth/pose"}
G = 9.80665


class _BagWriter:
    """One writer for ROS1 and ROS2: connections by topic, messages serialised as written."""

    def __init__(self, out: Path, ros: int, storage: str):
        from rosbags.typesys import Stores, get_types_from_msg, get_typestore

        self.ros = ros
        self.typestore = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.ROS2_HUMBLE)
        self.typestore.register(get_types_from_msg(NAVDATA_MSG, NAVDATA))
        if ros == 1:
            from rosbags.rosbag1 import Writer

            self.writer = Writer(out)
        elif ros == 2:
            from rosbags.rosbag2 import StoragePlugin, Writer

            plugins = {"sqlite3": StoragePlugin.SQLITE3, "mcap": StoragePlugin.MCAP}
            if storage not in plugins:
                raise TofmapError(f"unknown ROS2 storage '{storage}'; known: {', '.join(plugins)}")
            self.writer = Writer(out, version=9, storage_plugin=plugins[storage])
        else:
            raise TofmapError(f"ros must be 1 or 2, got {ros!r}")
        self.writer.open()
        self.connections: dict[str, object] = {}

    def add(self, topic: str, msgtype: str) -> None:
        self.connections[topic] = self.writer.add_connection(topic, msgtype, typestore=self.typestore)

    def types(self, name: str):
        return self.typestore.types[name]

    def header(self, t: float, frame_id: str):
        """(ns, std_msgs/Header) stamped ``t`` seconds."""
        sec = int(np.floor(t))
        nsec = int(round((t - sec) * 1e9))  # t - sec is exact: the stamp reads back as t
        sec, nsec = sec + nsec // 1_000_000_000, nsec % 1_000_000_000
        ns = sec * 1_000_000_000 + nsec
        stamp = self.types("builtin_interfaces/msg/Time")(sec=sec, nanosec=nsec)
        kwargs = {"seq": 0} if self.ros == 1 else {}
        return ns, self.types("std_msgs/msg/Header")(stamp=stamp, frame_id=frame_id, **kwargs)

    def write(self, topic: str, ns: int, msg) -> None:
        conn = self.connections[topic]
        raw = (self.typestore.serialize_ros1 if self.ros == 1 else self.typestore.serialize_cdr)(msg, conn.msgtype)
        self.writer.write(conn, ns, raw)


def write_rosbag(rec: Recording, out: str | Path, ros: int = 1, storage: str = "sqlite3", frames_as: str = "cloud",
                 topics: dict[str, str] | None = None, distortion: list[float] | None = None,
                 ground_truth: Trajectory | None = None) -> Path:
    """Write ``rec`` (frames, navdata, ground truth, whichever it has) into a new bag at
    ``out`` (ROS1: a ``.bag`` file; ROS2: a bag folder, ``storage`` sqlite3 or mcap).
    ``frames_as``: "cloud" (PointCloud2) or "depth" (32FC1 Image + CameraInfo; needs the
    recording's fx fy cx cy). ``ground_truth`` replaces the recording's. Returns ``out``."""
    out = Path(out)
    if out.exists():
        raise TofmapError("exists already: a bag is written new", path=out)
    if frames_as not in ("cloud", "depth"):
        raise TofmapError(f"frames_as must be 'cloud' or 'depth', got {frames_as!r}")
    names = {**DEFAULT_TOPICS, **(topics or {})}
    bag = _BagWriter(out, ros, storage)
    try:
        streams = []
        if rec.frames is not None and len(rec.frames):
            streams.append(_frame_messages(bag, rec, names, frames_as, distortion))
        if rec.navdata is not None:
            streams.append(_navdata_messages(bag, rec.navdata.table, names))
        gt = ground_truth if ground_truth is not None else rec.ground_truth
        if gt is not None:
            streams.append(_pose_messages(bag, gt, names["ground_truth"]))
        for ns, _, topic, msg in heapq.merge(*streams, key=lambda m: (m[0], m[1])):
            bag.write(topic, ns, msg)
        bag.writer.close()
    except BaseException:
        bag.writer.abort()
        shutil.rmtree(out) if out.is_dir() else out.unlink(missing_ok=True)
        raise
    return out


def _point_field(bag: _BagWriter, name: str, offset: int, datatype: int):
    return bag.types("sensor_msgs/msg/PointField")(name=name, offset=offset, datatype=datatype, count=1)


def _frame_messages(bag: _BagWriter, rec: Recording, names: dict, frames_as: str, distortion) -> Iterator[tuple]:
    """(ns, stream order, topic, message) of every frame, in time order."""
    frame_id = "pico_flexx_optical_frame"
    if frames_as == "cloud":
        bag.add(names["frames"], "sensor_msgs/msg/PointCloud2")
    else:
        intr = _intrinsics(rec)
        bag.add(names["depth"], "sensor_msgs/msg/Image")
        bag.add(names["camera_info"], "sensor_msgs/msg/CameraInfo")
    for i in range(len(rec.frames)):
        frame = rec.frames[i]
        ns, header = bag.header(float(rec.frames.timestamps[i]), frame_id)
        h, w = frame.shape
        if frames_as == "cloud":
            yield ns, 0, names["frames"], _cloud(bag, header, frame)
        else:
            z = np.ascontiguousarray(frame.xyz[..., 2], dtype="<f4")
            image = bag.types("sensor_msgs/msg/Image")(header=header, height=h, width=w, encoding="32FC1",
                                                       is_bigendian=0, step=w * 4,
                                                       data=np.frombuffer(z.tobytes(), dtype=np.uint8))
            yield ns, 0, names["depth"], image
            yield ns, 1, names["camera_info"], _camera_info(bag, header, intr, h, w, distortion)


def _cloud(bag: _BagWriter, header, frame):
    h, w = frame.shape
    amp = frame.amplitude
    fields = [("x", 7), ("y", 7), ("z", 7)] + ([("confidence", 7)] if frame.confidence is not None else []) \
        + ([("intensity", 7)] if amp is not None else [])
    step = 4 * len(fields)
    cols = [frame.xyz[..., 0], frame.xyz[..., 1], frame.xyz[..., 2]]
    cols += [frame.confidence] if frame.confidence is not None else []
    cols += [amp] if amp is not None else []
    data = np.stack([np.asarray(c, dtype="<f4").reshape(h, w) for c in cols], axis=-1)
    return bag.types("sensor_msgs/msg/PointCloud2")(
        header=header, height=h if frame.organised else 1, width=w if frame.organised else h * w,
        fields=[_point_field(bag, n, 4 * k, d) for k, (n, d) in enumerate(fields)], is_bigendian=False,
        point_step=step, row_step=step * (w if frame.organised else h * w),
        data=np.frombuffer(data.tobytes(), dtype=np.uint8), is_dense=False)


def _intrinsics(rec: Recording) -> dict:
    """fx fy cx cy (px): a depth layout's own (TUM), else the recording's camera."""
    if hasattr(rec.frames, "intrinsics"):
        return rec.frames.intrinsics()
    cam = rec.camera
    if None in (cam.fx, cam.fy, cam.cx, cam.cy):
        raise TofmapError("depth images need the recording's fx, fy, cx, cy (recording.toml [camera])",
                          path=rec.path)
    return {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy}


def _camera_info(bag: _BagWriter, header, intr: dict, h: int, w: int, distortion):
    fx, fy, cx, cy = (float(intr[k]) for k in ("fx", "fy", "cx", "cy"))
    k = np.array([fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0])
    p = np.array([fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0])
    roi = bag.types("sensor_msgs/msg/RegionOfInterest")(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    d = np.asarray(distortion if distortion is not None else [0.0] * 5, dtype=float)
    kwargs = dict(header=header, height=h, width=w, distortion_model="plumb_bob", binning_x=0, binning_y=0, roi=roi)
    if bag.ros == 1:
        return bag.types("sensor_msgs/msg/CameraInfo")(D=d, K=k, R=np.eye(3).ravel(), P=p, **kwargs)
    return bag.types("sensor_msgs/msg/CameraInfo")(d=d, k=k, r=np.eye(3).ravel(), p=p, **kwargs)


def _navdata_messages(bag: _BagWriter, table, names: dict) -> Iterator[tuple]:
    """Navdata messages (firmware attitude, accelerometer in g, odometry, altitude, state,
    motors; where the table has any of these) and Imu messages (gyro, accelerometer in
    m/s², float64; where it has a gyro) at every sample's time."""
    n = len(table)
    zero = np.zeros(n)

    def col(name, scale=1.0):
        return table[name].to_numpy(dtype=float) * scale if name in table else zero

    deg = 180.0 / np.pi
    values = {"rotX": col("roll", deg), "rotY": col("pitch", deg), "rotZ": col("yaw", deg), "ax": col("ax", 1 / G),
              "ay": col("ay", 1 / G), "az": col("az", 1 / G), "vx": col("vx", 1e3), "vy": col("vy", 1e3),
              "vz": col("vz", 1e3)}
    altd = np.rint(np.nan_to_num(col("altitude", 1e3))).astype(np.int64)
    state = np.nan_to_num(col("state")).astype(np.int64)
    motors = {f"motor{k}": np.clip(np.nan_to_num(col(f"motor{k}")), 0, 255).astype(np.int64) for k in range(1, 5)}
    navdata_type = bag.types(NAVDATA)
    has_navdata = bool(set(table.columns) & {"state", "roll", "pitch", "yaw", "vx", "vy", "vz", "altitude"})
    if has_navdata:
        bag.add(names["navdata"], NAVDATA)
    has_imu = all(c in table for c in ("gx", "gy", "gz"))
    if has_imu:
        bag.add(names["imu"], "sensor_msgs/msg/Imu")
        vector = bag.types("geometry_msgs/msg/Vector3")
        quaternion = bag.types("geometry_msgs/msg/Quaternion")
        imu_type = bag.types("sensor_msgs/msg/Imu")
        no_orientation = np.array([-1.0] + [0.0] * 8)
    empty_u32, empty_f32 = np.zeros(0, np.uint32), np.zeros(0, np.float32)
    t = table["t"].to_numpy(dtype=float)
    for k in range(n):
        ns, header = bag.header(float(t[k]), "ardrone_base_link")
        msg = navdata_type(header=header, batteryPercent=100.0, state=int(state[k]), magX=0, magY=0, magZ=0,
                           pressure=0, temp=0, wind_speed=0.0, wind_angle=0.0, wind_comp_angle=0.0,
                           altd=int(altd[k]), **{f: float(v[k]) for f, v in values.items()},
                           **{f: int(v[k]) for f, v in motors.items()}, tags_count=0, tags_type=empty_u32,
                           tags_xc=empty_u32, tags_yc=empty_u32, tags_width=empty_u32, tags_height=empty_u32,
                           tags_orientation=empty_f32, tags_distance=empty_f32, tm=float(t[k] - t[0]) * 1e6)
        if has_navdata:
            yield ns, 2, names["navdata"], msg
        if has_imu:
            imu = imu_type(header=header, orientation=quaternion(x=0.0, y=0.0, z=0.0, w=1.0),
                           orientation_covariance=no_orientation,
                           angular_velocity=vector(x=float(table["gx"].iat[k]), y=float(table["gy"].iat[k]),
                                                   z=float(table["gz"].iat[k])),
                           angular_velocity_covariance=np.zeros(9),
                           linear_acceleration=vector(x=float(col("ax")[k]), y=float(col("ay")[k]),
                                                      z=float(col("az")[k])),
                           linear_acceleration_covariance=np.zeros(9))
            yield ns, 3, names["imu"], imu


def _pose_messages(bag: _BagWriter, traj: Trajectory, topic: str) -> Iterator[tuple]:
    bag.add(topic, "geometry_msgs/msg/PoseStamped")
    point, quaternion = bag.types("geometry_msgs/msg/Point"), bag.types("geometry_msgs/msg/Quaternion")
    pose_type, stamped = bag.types("geometry_msgs/msg/Pose"), bag.types("geometry_msgs/msg/PoseStamped")
    quats = traj.rotations.as_quat()
    for k in range(len(traj)):
        ns, header = bag.header(float(traj.t[k]), "world")
        x, y, z = (float(v) for v in traj.positions[k])
        qx, qy, qz, qw = (float(v) for v in quats[k])
        yield ns, 4, topic, stamped(header=header, pose=pose_type(position=point(x=x, y=y, z=z),
                                                                 orientation=quaternion(x=qx, y=qy, z=qz, w=qw)))
