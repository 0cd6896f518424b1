"""ROS bags read with the pure-Python ``rosbags`` library (no ROS install): a ROS1
``.bag``, or a ROS2 bag (a folder with ``metadata.yaml``, or its ``.db3``/``.mcap``).

Topics are found by message type (``ROLES``), or named by ``topics`` (``--topics
frames=/…,navdata=/…``). A message's time is its ``header.stamp`` (s), read at open
from the first bytes of each message; frames are deserialised one at a time when asked
for (positions in the bag indexed at open, nothing extracted).

- frames: ``sensor_msgs/PointCloud2`` (organised, e.g. 224 × 171, or unorganised; fields
  x y z in the camera frame C, metres; optional intensity/amplitude → amplitude and
  confidence; noise is not read) or ``sensor_msgs/Image`` depth (16UC1/mono16 mm,
  32FC1 m; 0 or NaN invalid) back-projected with ``sensor_msgs/CameraInfo`` (K, and D
  as [k1, k2, p1, p2, k3]).
- navdata: ``ardrone_autonomy/Navdata`` (definition from the bag's connection, else
  ``NAVDATA_MSG``) mapped by ``NAVDATA_COLUMNS``; with a ``sensor_msgs/Imu`` topic its
  angular velocity (rad/s) gives gx gy gz, interpolated to the Navdata times. An Imu
  alone gives t, ax ay az (m/s²), gx gy gz and, where it has an orientation, roll pitch
  yaw. Vectors are taken as body axes B.
- ground truth: ``geometry_msgs/PoseStamped`` or ``nav_msgs/Odometry`` poses.
Samples whose stamp goes back or repeats are dropped and counted in the report.
"""
from __future__ import annotations

import struct
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from tofmap.errors import TofmapError
from tofmap.read.ardrone_mat import gyro_at, increasing_samples
from tofmap.read.frames import Frame, FrameSource, clean_xyz, normalise_confidence
from tofmap.read.navdata_text import STREAM, NavData, report_time_order
from tofmap.read.pinhole import pixel_rays
from tofmap.read.report import ReadReport
from tofmap.trajectory import Trajectory
from tofmap.units import si_scale, wrap_angle

BAG_SUFFIXES = (".bag", ".db3", ".mcap")
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
IMAGE = "sensor_msgs/msg/Image"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
NAVDATA = "ardrone_autonomy/msg/Navdata"
IMU = "sensor_msgs/msg/Imu"
POSE_STAMPED = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
#: role → the message types that fill it, in order of preference
ROLES = {"frames": (POINTCLOUD2, IMAGE), "camera_info": (CAMERA_INFO,), "navdata": (NAVDATA,), "imu": (IMU,),
         "ground_truth": (POSE_STAMPED, ODOMETRY)}
#: depth image encoding → metres per unit
DEPTH_ENCODINGS = {"16UC1": 0.001, "mono16": 0.001, "32FC1": 1.0}
#: PointField datatype → numpy type
POINT_FIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
AMPLITUDE_FIELDS = ("intensity", "amplitude", "gray_value", "grayValue")
CONFIDENCE_FIELDS = ("confidence", "depth_confidence", "depthConfidence")
#: (tofmap column, Navdata field, unit of the field); fields a Navdata variant lacks are left out
NAVDATA_COLUMNS = [("state", "state", ""), ("roll", "rotX", "deg"), ("pitch", "rotY", "deg"),
                   ("yaw", "rotZ", "deg"), ("ax", "ax", "g"), ("ay", "ay", "g"), ("az", "az", "g"),
                   ("vx", "vx", "mm/s"), ("vy", "vy", "mm/s"), ("vz", "vz", "mm/s"), ("altitude", "altd", "mm"),
                   ("motor1", "motor1", ""), ("motor2", "motor2", ""), ("motor3", "motor3", ""),
                   ("motor4", "motor4", ""), ("magX", "magX", ""), ("magY", "magY", ""), ("magZ", "magZ", ""),
                   ("batteryPercent", "batteryPercent", "")]

#: ardrone_autonomy's msg/Navdata.msg (md5 e1169f766234363125ac62c9a3f87eeb), for bags without its definition
NAVDATA_MSG = """Header header
float32 batteryPercent
uint32 state
int32 magX
int32 magY
int32 magZ
int32 pressure
int32 temp
float32 wind_speed
float32 wind_angle
float32 wind_comp_angle
float32 rotX
float32 rotY
float32 rotZ
int32 altd
float32 vx
float32 vy
float32 vz
float32 ax
float32 ay
float32 az
uint8 motor1
uint8 motor2
uint8 motor3
uint8 motor4
uint32 tags_count
uint32[] tags_type
uint32[] tags_xc
uint32[] tags_yc
uint32[] tags_width
uint32[] tags_height
float32[] tags_orientation
float32[] tags_distance
float32 tm
"""


def is_bag(path: str | Path) -> bool:
    """A ROS1 .bag, a ROS2 .db3/.mcap file, or a ROS2 bag folder (with metadata.yaml)."""
    path = Path(path)
    if path.is_dir():
        return (path / "metadata.yaml").is_file()
    return path.suffix.lower() in BAG_SUFFIXES


def parse_topics(text: str | None) -> dict[str, str]:
    """``frames=/a,navdata=/b`` → {"frames": "/a", "navdata": "/b"}; roles as ``ROLES``."""
    if text is None:
        return {}
    out = {}
    for item in text.split(","):
        role, sep, topic = (part.strip() for part in item.strip().partition("="))
        if not sep or not topic:
            raise TofmapError(f"--topics '{item.strip()}': expected ROLE=/topic, e.g. frames=/pico_flexx/points")
        if role not in ROLES:
            raise TofmapError(f"--topics: unknown role '{role}'; known: {', '.join(ROLES)}")
        if role in out:
            raise TofmapError(f"--topics: role '{role}' given twice ({out[role]}, {topic})")
        out[role] = topic
    return out


def _stamp_ns(raw: bytes | memoryview, ros2: bool) -> int:
    """``header.stamp`` (ns) from a serialised message starting with a std_msgs/Header:
    ROS1 uint32 seq, uint32 sec, uint32 nsec; CDR a 4-byte encapsulation, int32 sec, uint32 nanosec."""
    order = "<" if not ros2 or raw[1] == 1 else ">"
    sec, nsec = struct.unpack_from(order + ("iI" if ros2 else "II"), raw, 4)
    return sec * 1_000_000_000 + nsec


def seconds(ns: np.ndarray) -> np.ndarray:
    """Stamps in ns as float64 s, sec + nsec·1e-9 (ns·1e-9 would round at 1e9 s)."""
    return (ns // 1_000_000_000).astype(np.float64) + (ns % 1_000_000_000) * 1e-9


class Bag:
    """An open ROS1 or ROS2 bag: its topics and types, raw messages of a topic in bag
    order, and a typestore holding every type it uses (the bag's own definitions for
    types the ROS distribution's store lacks)."""

    def __init__(self, path: str | Path):
        from rosbags.rosbag1 import Reader as Reader1
        from rosbags.rosbag2 import Reader as Reader2
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        if not self.path.exists():
            raise TofmapError("no such ROS bag", path=self.path)
        self.ros2 = self.path.is_dir() or self.path.suffix.lower() != ".bag"
        target = self.path
        if self.ros2 and self.path.is_file() and (self.path.parent / "metadata.yaml").is_file():
            target = self.path.parent  # the .db3/.mcap of a bag folder: read the folder (split bags too)
        try:
            self.reader = (Reader2 if self.ros2 else Reader1)(target)
            self.reader.open()
        except Exception as exc:  # rosbags raises several kinds; all mean the same to a user
            reason = _reason(exc)
            if "index" in reason.lower() and not self.ros2:
                raise TofmapError("a ROS1 bag whose index is damaged or missing (cut short while recording?): "
                                  "`rosbag reindex` it", path=self.path) from None
            raise TofmapError(f"not a readable ROS{2 if self.ros2 else 1} bag ({reason})", path=self.path) from None
        self.typestore = get_typestore(Stores.ROS2_HUMBLE if self.ros2 else Stores.ROS1_NOETIC)
        self.topics = {c.topic: c.msgtype for c in self.reader.connections}
        self._register_types()

    def _register_types(self) -> None:
        from rosbags.interfaces import MessageDefinitionFormat
        from rosbags.typesys import get_types_from_idl, get_types_from_msg

        known = self.typestore.fielddefs
        types = {}
        for conn in self.reader.connections:
            if conn.msgtype in known or conn.msgtype in types:
                continue
            try:
                if conn.msgdef.format == MessageDefinitionFormat.MSG and conn.msgdef.data:
                    found = get_types_from_msg(conn.msgdef.data, conn.msgtype)
                elif conn.msgdef.format == MessageDefinitionFormat.IDL and conn.msgdef.data:
                    found = get_types_from_idl(conn.msgdef.data)
                elif conn.msgtype == NAVDATA:
                    found = get_types_from_msg(NAVDATA_MSG, NAVDATA)
                else:
                    continue  # a type tofmap does not read, without a definition: never deserialised
            except Exception as exc:
                raise TofmapError(f"the message definition of {conn.msgtype} on {conn.topic} does not parse "
                                  f"({_reason(exc)})", path=self.path) from None
            types.update({k: v for k, v in found.items() if k not in known})
        self.typestore.register(types)

    def describe_topics(self) -> str:
        return ", ".join(f"{t} ({m})" for t, m in sorted(self.topics.items())) or "none"

    def connections(self, topic: str) -> list:
        return [c for c in self.reader.connections if c.topic == topic]

    def messages(self, topic: str, start_ns: int | None = None) -> Iterator[tuple[int, bytes]]:
        """(bag time ns, raw bytes) of ``topic`` in bag order, from bag time ``start_ns``."""
        try:
            for _, bag_time, raw in self.reader.messages(self.connections(topic), start=start_ns):
                yield bag_time, raw
        except TofmapError:
            raise
        except Exception as exc:
            raise TofmapError(f"cannot read topic {topic} ({_reason(exc)}): the bag is damaged or cut short",
                              path=self.path) from None

    def stamp_ns(self, raw, topic: str) -> int:
        try:
            return _stamp_ns(raw, self.ros2)
        except struct.error:
            raise TofmapError(f"a message on {topic} is too short to hold a header", path=self.path) from None

    def deserialize(self, raw, msgtype: str, where: str):
        try:
            if self.ros2:
                return self.typestore.deserialize_cdr(raw, msgtype)
            return self.typestore.deserialize_ros1(raw, msgtype)
        except Exception as exc:
            raise TofmapError(f"a {msgtype} message does not deserialise ({_reason(exc)})", path=where) from None

    def read_all(self, topic: str) -> tuple[np.ndarray, list]:
        """Stamps (s) and deserialised messages of every message on ``topic``, bag order."""
        msgtype = self.topics[topic]
        stamps, msgs = [], []
        for _, raw in self.messages(topic):
            stamps.append(self.stamp_ns(raw, topic))
            msgs.append(self.deserialize(raw, msgtype, f"{self.path} {topic}"))
        return seconds(np.asarray(stamps, dtype=np.int64)), msgs

    def close(self) -> None:
        self.reader.close()


def _reason(exc: Exception) -> str:
    text = " ".join(str(a) for a in exc.args) if exc.args else type(exc).__name__
    return text.strip().rstrip(".") or type(exc).__name__


def select_topics(bag: Bag, named: dict[str, str]) -> dict[str, str]:
    """Role → topic: the topics ``named`` (each checked to be in the bag with a type of
    its role), the others found by type (for frames a PointCloud2 before an Image, a depth
    name before others; camera info beside the frames). Ambiguity is an error."""
    chosen = {}
    for role, topic in named.items():
        if topic not in bag.topics:
            raise TofmapError(f"--topics {role}={topic}: no such topic in the bag; its topics: "
                              f"{bag.describe_topics()}", path=bag.path)
        if bag.topics[topic] not in ROLES[role]:
            raise TofmapError(f"--topics {role}={topic}: the topic is {bag.topics[topic]}, a {role} topic is "
                              f"{' or '.join(ROLES[role])}", path=bag.path)
        chosen[role] = topic
    for role, types in ROLES.items():
        if role in chosen:
            continue
        for msgtype in types:
            found = sorted(t for t, m in bag.topics.items() if m == msgtype)
            if role == "frames" and msgtype == IMAGE and len(found) > 1:
                found = [t for t in found if "depth" in t.lower()] or found
            if role == "camera_info" and len(found) > 1 and "frames" in chosen:
                found = [t for t in found if t.rsplit("/", 1)[0] == chosen["frames"].rsplit("/", 1)[0]] or found
            if len(found) > 1:
                raise TofmapError(f"several {msgtype} topics ({', '.join(found)}): name the {role} topic with "
                                  f"--topics {role}=TOPIC", path=bag.path)
            if found:
                chosen[role] = found[0]
                break
    return chosen


def _ordered(stamps_ns: np.ndarray, stream: str, report: ReadReport, what: str) -> np.ndarray:
    """Bag positions sorted by stamp; a message repeating an earlier stamp is dropped and counted."""
    order = np.argsort(stamps_ns, kind="stable")
    repeat = np.zeros(len(order), dtype=bool)
    repeat[1:] = stamps_ns[order][1:] == stamps_ns[order][:-1]
    for p in order[repeat]:
        report.add(stream, f"{what} repeating an earlier header.stamp, dropped", f"message {p}")
    return order[~repeat]


def camera_info_intrinsics(msg, where: str) -> dict:
    """fx fy cx cy (pixels), distortion [k1, k2, p1, p2, k3] or None, width and height of a CameraInfo."""
    k = np.asarray(getattr(msg, "K", getattr(msg, "k", None)), dtype=float).ravel()
    d = np.asarray(getattr(msg, "D", getattr(msg, "d", [])), dtype=float).ravel()
    model = msg.distortion_model or "plumb_bob"
    if len(k) != 9 or not np.all(np.isfinite(k)) or k[0] <= 0 or k[4] <= 0:
        raise TofmapError(f"CameraInfo K {k.tolist()} is not a pinhole matrix with fx, fy > 0", path=where, field="K")
    supported = model in ("plumb_bob", "rational_polynomial") and not np.any(d[5:])
    if d.any() and not supported:
        raise TofmapError(f"CameraInfo distortion '{model}' {d.tolist()} is not supported (tofmap undistorts "
                          "plumb_bob [k1, k2, p1, p2, k3])", path=where, field="D")
    dist = (list(d[:5]) + [0.0] * 5)[:5] if d.any() else None
    return {"fx": k[0], "fy": k[4], "cx": k[2], "cy": k[5], "distortion": dist,
            "width": int(msg.width), "height": int(msg.height)}


class RosbagFrames(FrameSource):
    """The frames of one PointCloud2 topic of a bag, read lazily: the stamps and bag
    positions are indexed at open, a message is deserialised when its frame is asked
    for (one open reader, reopened after pickling; sequential reads go on from the last
    message read)."""

    format_name = "rosbag"

    def __init__(self, bag: Bag, topic: str, report: ReadReport):
        self.path, self.topic, self.msgtype = bag.path, topic, bag.topics[topic]
        bag_times, stamps = [], []
        for bag_time, raw in bag.messages(topic):
            bag_times.append(bag_time)
            stamps.append(bag.stamp_ns(raw, topic))
        if not stamps:
            raise TofmapError(f"the frames topic {topic} has no messages", path=bag.path)
        stamps_ns, self.bag_times = np.asarray(stamps, dtype=np.int64), np.asarray(bag_times, dtype=np.int64)
        self.positions = _ordered(stamps_ns, "frames", report, "frames")
        self.timestamps = seconds(stamps_ns[self.positions])
        # rank of each message among those with the same bag time (bag order)
        first = np.searchsorted(self.bag_times, self.bag_times, side="left")
        self.ranks = np.arange(len(self.bag_times)) - first if np.all(np.diff(self.bag_times) >= 0) else None
        self._bag, self._cursor, self._lock = bag, None, threading.Lock()

    def __getstate__(self):
        state = dict(self.__dict__)
        state.update(_bag=None, _cursor=None, _lock=None, _ray_cache=None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.Lock()

    def describe(self, i: int) -> str:
        return str(self.path)

    def _raw(self, p: int):
        """Raw bytes of the message at bag position p."""
        if self._bag is None:
            self._bag = Bag(self.path)
        if self._cursor is not None and self._cursor[1] == p:
            it = self._cursor[0]
        elif self.ranks is None:  # bag order not by time (never seen): walk from the start
            it = self._bag.messages(self.topic)
            for _ in range(p):
                next(it)
        else:
            it = self._bag.messages(self.topic, start_ns=int(self.bag_times[p]))
            for _ in range(int(self.ranks[p])):
                next(it)
        try:
            _, raw = next(it)
        except StopIteration:
            raise TofmapError("the bag holds fewer messages than at open", path=self.path) from None
        self._cursor = (it, p + 1)
        return raw

    def _read(self, i: int) -> Frame:
        with self._lock:
            raw = self._raw(int(self.positions[i]))
            msg = self._bag.deserialize(raw, self.msgtype, self.describe(i))
        return self._frame(msg, i, self.describe(i))

    def _frame(self, msg, i: int, where: str) -> Frame:
        return cloud_frame(msg, i, float(self.timestamps[i]), where)


class RosbagDepthFrames(RosbagFrames):
    """The frames of one depth Image topic of a bag (read lazily as ``RosbagFrames``),
    back-projected through pinhole ``intrinsics`` (fx fy cx cy px, distortion)."""

    def __init__(self, bag: Bag, topic: str, report: ReadReport, intrinsics: dict):
        super().__init__(bag, topic, report)
        self._intrinsics, self._ray_cache = intrinsics, None

    def intrinsics(self) -> dict:
        """fx, fy, cx, cy (pixels) and distortion of the depth images."""
        return dict(self._intrinsics)

    def _frame(self, msg, i: int, where: str) -> Frame:
        scale = DEPTH_ENCODINGS.get(msg.encoding)
        if scale is None:
            raise TofmapError(f"depth image encoding '{msg.encoding}' is not read; tofmap reads "
                              f"{', '.join(DEPTH_ENCODINGS)} (16-bit mm, 32-bit float m)", path=where, frame=i)
        h, w = int(msg.height), int(msg.width)
        intr = self._intrinsics
        if (intr.get("width"), intr.get("height")) not in ((w, h), (0, 0), (None, None)):
            raise TofmapError(f"depth image is {w}×{h}, its CameraInfo {intr['width']}×{intr['height']}",
                              path=where, frame=i)
        dtype = np.dtype("u2" if scale != 1.0 else "f4").newbyteorder(">" if msg.is_bigendian else "<")
        row = w * dtype.itemsize
        data = np.asarray(msg.data, dtype=np.uint8)
        if int(msg.step) < row or len(data) < h * int(msg.step):
            raise TofmapError(f"depth image data holds {len(data)} bytes, {h} rows of step {msg.step} need "
                              f"{h * int(msg.step)} (each at least {row})", path=where, frame=i)
        depth = data[:h * int(msg.step)].reshape(h, int(msg.step))[:, :row].copy().view(dtype)
        z = depth.astype(np.float32) * np.float32(scale) if scale != 1.0 else depth.astype(np.float32)
        rays = self._rays((h, w))
        return Frame(i, float(self.timestamps[i]), clean_xyz(rays * z[..., None]))

    def _rays(self, shape: tuple[int, int]) -> np.ndarray:
        if self._ray_cache is None or self._ray_cache[0] != shape:
            intr = {k: self._intrinsics[k] for k in ("fx", "fy", "cx", "cy", "distortion")}
            self._ray_cache = (shape, pixel_rays(shape, intr, self.path))
        return self._ray_cache[1]


def cloud_frame(msg, i: int, t: float, where: str) -> Frame:
    """A Frame from a PointCloud2: organised (H, W) when height > 1, else unorganised."""
    fields = {f.name: f for f in msg.fields}
    missing = [n for n in "xyz" if n not in fields]
    if missing:
        raise TofmapError(f"PointCloud2 has no field {', '.join(missing)} (fields: {', '.join(fields) or 'none'})",
                          path=where, frame=i)
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for name in ["x", "y", "z"] + [n for n in AMPLITUDE_FIELDS + CONFIDENCE_FIELDS if n in fields]:
        f = fields[name]
        if f.datatype not in POINT_FIELD_TYPES:
            raise TofmapError(f"PointCloud2 field '{name}' has unknown datatype {f.datatype}", path=where, frame=i)
        names.append(name)
        formats.append(order + POINT_FIELD_TYPES[f.datatype])
        offsets.append(int(f.offset))
    step, h, w = int(msg.point_step), int(msg.height), int(msg.width)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    data = np.asarray(msg.data, dtype=np.uint8)
    row = w * step
    if int(msg.row_step) < row or len(data) < h * int(msg.row_step) or max(offsets) >= step:
        raise TofmapError(f"PointCloud2 data holds {len(data)} bytes, {h} rows of row_step {msg.row_step} "
                          f"(point_step {step}, width {w}) need {h * int(msg.row_step)}", path=where, frame=i)
    if int(msg.row_step) != row:
        data = data[:h * int(msg.row_step)].reshape(h, int(msg.row_step))[:, :row].copy()
    points = np.frombuffer(data[:h * row].tobytes() if not data.flags.c_contiguous else data[:h * row],
                           dtype=dtype, count=h * w)
    shape = (h, w) if h > 1 else (h * w, 1)
    xyz = clean_xyz(np.stack([points["x"], points["y"], points["z"]], axis=-1).reshape(*shape, 3))
    amp = next((points[n].astype(np.float32).reshape(shape) for n in AMPLITUDE_FIELDS if n in names), None)
    conf = next((normalise_confidence(points[n].reshape(shape)) for n in CONFIDENCE_FIELDS if n in names), None)
    return Frame(i, t, xyz, conf, amp, organised=h > 1)


def _increasing(t: np.ndarray, msgs: list, stream: str, report: ReadReport) -> tuple[np.ndarray, list]:
    keep = increasing_samples(t, stream, report)
    return t[keep], [msgs[k] for k in keep]


def _vectors(msgs: list, attr: str) -> np.ndarray:
    return np.array([[getattr(m, attr).x, getattr(m, attr).y, getattr(m, attr).z] for m in msgs], dtype=float)


def read_navdata(bag: Bag, navdata_topic: str | None, imu_topic: str | None, report: ReadReport) -> NavData | None:
    """Navdata in SI, body axes: from Navdata messages (gyro from the Imu topic, if any),
    or from an Imu topic alone; None without either."""
    if navdata_topic is None and imu_topic is None:
        return None
    table, units, file_units = {}, {"t": "s"}, {"t": "s"}
    imu = None
    if imu_topic is not None:
        t_imu, imu_msgs = _increasing(*bag.read_all(imu_topic), stream=imu_topic, report=report)
        if len(t_imu) == 0:
            raise TofmapError(f"the Imu topic {imu_topic} has no messages", path=bag.path)
        imu = (t_imu, imu_msgs)
    if navdata_topic is not None:
        t, msgs = _increasing(*bag.read_all(navdata_topic), stream=navdata_topic, report=report)
        if len(t) == 0:
            raise TofmapError(f"the Navdata topic {navdata_topic} has no messages", path=bag.path)
        table["t"] = t
        have = set(msgs[0].__dataclass_fields__) if hasattr(msgs[0], "__dataclass_fields__") else set(dir(msgs[0]))
        for column, name, unit in NAVDATA_COLUMNS:
            if name not in have:
                continue
            units[column], scale = si_scale(unit)
            file_units[column] = unit
            table[column] = np.array([getattr(m, name) for m in msgs], dtype=float) * scale
        table["yaw"] = wrap_angle(table["yaw"])
        if imu is not None:
            if len(imu[0]) < 2:
                raise TofmapError(f"the Imu topic {imu_topic} has fewer than 2 usable messages", path=bag.path)
            gyro = gyro_at(t, imu[0], _vectors(imu[1], "angular_velocity").T, report)
            for k, axis in enumerate("xyz"):
                table[f"g{axis}"], units[f"g{axis}"], file_units[f"g{axis}"] = gyro[k], "rad/s", "rad/s"
    else:
        t, msgs = imu
        table["t"] = t
        acc, gyro = _vectors(msgs, "linear_acceleration"), _vectors(msgs, "angular_velocity")
        for k, axis in enumerate("xyz"):
            table[f"a{axis}"], units[f"a{axis}"], file_units[f"a{axis}"] = acc[:, k], "m/s2", "m/s^2"
        for k, axis in enumerate("xyz"):
            table[f"g{axis}"], units[f"g{axis}"], file_units[f"g{axis}"] = gyro[:, k], "rad/s", "rad/s"
        given = np.array([m.orientation_covariance[0] != -1 for m in msgs])
        if given.all():
            q = np.array([[m.orientation.x, m.orientation.y, m.orientation.z, m.orientation.w] for m in msgs])
            yaw, pitch, roll = Rotation.from_quat(q).as_euler("ZYX").T
            for name, v in (("roll", roll), ("pitch", pitch), ("yaw", wrap_angle(yaw))):
                table[name], units[name], file_units[name] = v, "rad", "rad"
    frame = pd.DataFrame(table)
    report_time_order(frame["t"].to_numpy(), [f"sample {k}" for k in range(len(frame))], report, STREAM)
    for name in frame.columns[1:]:
        for k in np.flatnonzero(~np.isfinite(frame[name].to_numpy())):
            report.add(STREAM, f"non-finite values in '{name}' (kept as NaN)", f"sample {k}")
    return NavData(table=frame, units=units, file_units=file_units, path=bag.path, report=ReadReport())


def read_ground_truth(bag: Bag, topic: str, report: ReadReport) -> Trajectory:
    """PoseStamped or Odometry poses as a Trajectory (stamps s, metres, rotations)."""
    t, msgs = bag.read_all(topic)
    poses = [m.pose.pose if bag.topics[topic] == ODOMETRY else m.pose for m in msgs]
    pos = np.array([[p.position.x, p.position.y, p.position.z] for p in poses], dtype=float).reshape(-1, 3)
    quat = np.array([[p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w] for p in poses],
                    dtype=float).reshape(-1, 4)
    good = np.isfinite(pos).all(axis=1) & np.isfinite(quat).all(axis=1) & (np.abs(np.linalg.norm(quat, axis=1) - 1)
                                                                           < 0.1)
    for k in np.flatnonzero(~good):
        report.add(topic, "poses without a finite position and unit quaternion, dropped", f"message {k}")
    idx = np.flatnonzero(good)
    idx = idx[increasing_samples(t[idx], topic, report)]
    if len(idx) == 0:
        raise TofmapError(f"the ground-truth topic {topic} has no valid poses", path=bag.path)
    return Trajectory(t[idx], pos[idx], Rotation.from_quat(quat[idx]))


@dataclass
class BagContents:
    """What ``open_rosbag`` found: the lazy frames, navdata, ground truth, the topic of
    each role, the camera intrinsics (depth images) and the findings."""

    frames: RosbagFrames | None
    navdata: NavData | None
    ground_truth: Trajectory | None
    topics: dict[str, str]
    intrinsics: dict | None = None
    report: ReadReport = field(default_factory=ReadReport)


def open_rosbag(path: str | Path, topics: dict[str, str] | None = None,
                intrinsics: dict | None = None) -> BagContents:
    """Open a bag: frames indexed (read lazily), navdata and ground truth read now.
    ``topics`` names topics by role (``ROLES``); ``intrinsics`` (fx fy cx cy, e.g. from
    recording.toml) serve depth images when the bag has no CameraInfo."""
    bag = Bag(path)
    chosen = select_topics(bag, topics or {})
    if "frames" not in chosen and "navdata" not in chosen and "imu" not in chosen:
        bag.close()
        raise TofmapError("the bag has no frames (sensor_msgs/PointCloud2 or Image) and no navdata "
                          "(ardrone_autonomy/Navdata or sensor_msgs/Imu); its topics: " + bag.describe_topics(),
                          path=bag.path)
    report = ReadReport()
    frames, intr = None, None
    if "frames" in chosen:
        if bag.topics[chosen["frames"]] == IMAGE:
            if "camera_info" in chosen:
                info_topic = chosen["camera_info"]
                raw = next((r for _, r in bag.messages(info_topic)), None)
                if raw is None:
                    raise TofmapError(f"the CameraInfo topic {info_topic} has no messages", path=bag.path)
                intr = camera_info_intrinsics(bag.deserialize(raw, CAMERA_INFO, f"{bag.path} {info_topic}"),
                                              f"{bag.path} {info_topic}")
            elif intrinsics and all(k in intrinsics for k in ("fx", "fy", "cx", "cy")):
                intr = {"distortion": None, **intrinsics}
            else:
                raise TofmapError(f"depth images on {chosen['frames']} need a sensor_msgs/CameraInfo topic "
                                  "(--topics camera_info=…) or fx, fy, cx, cy in recording.toml [camera]",
                                  path=bag.path)
        frames = RosbagFrames(bag, chosen["frames"], report) if intr is None else \
            RosbagDepthFrames(bag, chosen["frames"], report, intr)
    navdata = read_navdata(bag, chosen.get("navdata"), chosen.get("imu"), report)
    gt = read_ground_truth(bag, chosen["ground_truth"], report) if "ground_truth" in chosen else None
    if frames is None:
        bag.close()
    return BagContents(frames, navdata, gt, chosen, intr, report)
