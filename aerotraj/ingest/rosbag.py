"""Recorded flights from ROS bags: ROS 1 `.bag`, ROS 2 `.db3` / `.mcap` (files or rosbag2 folders).

Library: `rosbags` (pure Python, no ROS install) opens every format through `AnyReader` and
deserialises with the type definitions stored in the bag (or its ROS 1 Noetic / ROS 2 Humble
typestore). A truncated MCAP file (no footer, so `rosbags` refuses it) is salvaged with the `mcap`
library's linear `StreamReader` up to the damage, a ROS 1 bag without a usable index (the
recorder was killed, the file cut short) chunk by chunk with rosbags' own record parser (rosbags
has no reindexing). PointCloud2 blobs are decoded in
`aerotraj.ingest.layouts`.

Topics are chosen by name or, when not given, by type (the busiest topic of the type):
sensor_msgs/PointCloud2 (LiDAR), sensor_msgs/NavSatFix (GPS), sensor_msgs/Imu, and /tf_static
plus /tf for the LiDAR mount (`base_frame` <- the cloud's frame_id, chained through the tree).

Each cloud becomes the same `aerotraj.frame.Frame` the simulator yields:

* points: valid returns only (finite and not all-zero), float32, sensor frame;
* ring / column (uint16): organised clouds (Ouster) give the ring field (else the row) and the
  index within the row, as the driver laid them out (Ouster row 0 is its top beam, unlike the
  simulator's lowest-first; nothing is reordered). Unorganised clouds with a ring field (Velodyne)
  get the column from the azimuth, in bins of the LiDAR preset's horizontal resolution or, without
  one, of the resolution measured from the cloud (the median azimuth step along a ring);
* t: the header stamp in seconds (the log time where a driver leaves the stamp at 0), as recorded
  (epoch seconds for a real flight); per-point times are not kept (`Frame` is instantaneous);
* gps: the latest NavSatFix received before the cloud; std_h / std_v from its covariance
  (GpsFix's defaults where the covariance type is UNKNOWN); status from NavSatStatus;
* imu: the Imu samples received since the previous cloud (t, ax, ay, az, gx, gy, gz);
* mount: from tf, identity when there is none; pose_true None; sensor: the LiDAR preset's name
  when given, else the cloud's frame_id (else the topic).

Nothing here raises on a damaged bag once it opened: what could not be read is logged (logger
`aerotraj.ingest`) and collected in a `Problems` list, and reading goes on where it can.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from aerotraj.errors import InputError
from aerotraj.frame import Frame, GpsFix
from aerotraj.ingest.layouts import Cloud, decode_cloud

log = logging.getLogger("aerotraj.ingest")

POINTCLOUD2, NAVSATFIX, IMU = "sensor_msgs/msg/PointCloud2", "sensor_msgs/msg/NavSatFix", "sensor_msgs/msg/Imu"
TF = "tf2_msgs/msg/TFMessage"
ROLES = {"lidar": POINTCLOUD2, "gps": NAVSATFIX, "imu": IMU}


class Problems(list):
    """Warnings about one bag, each logged once when first met."""

    def add(self, text: str) -> None:
        if text not in self:
            log.warning(text)
            self.append(text)


# ---------------------------------------------------------------- opening a bag


@dataclass
class _Topic:
    name: str
    type: str
    count: int


class _Bag:
    """The messages of one bag, whichever reader can give them: (topic, type, log time ns, raw)."""

    def __init__(self, path, problems: Problems):
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        self.problems = problems
        if not self.path.exists():
            raise InputError("bag", str(path), "does not exist")
        ros1 = self.path.suffix == ".bag"
        self.format = "ros1" if ros1 else self._ros2_format()
        self.reader = None
        self.salvage = None
        store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
        try:
            reader = AnyReader([self.path], default_typestore=store)
            reader.open()
        except Exception as exc:  # noqa: BLE001 - whatever a reader trips on, the user gets one clear line
            salvage = _Ros1Salvage if ros1 else _McapSalvage if self.format.endswith("mcap") else None
            files = [self.path] if self.path.is_file() else sorted(self.path.glob("*.mcap"))
            if salvage is not None and len(files) == 1:
                problems.add(f"{files[0].name}: the bag's index is unreadable ({exc}); reading it linearly up to the damage")
                self.salvage = salvage(files[0], problems)
                self.topics = self.salvage.topics
                if not self.topics:  # damage in the first chunk, or channels kept only in the lost summary
                    raise InputError("bag", str(path), f"cannot be read: {exc}, and the part before the damage "
                                                       "holds no complete chunk with channel definitions") from None
                return
            raise InputError("bag", str(path), f"cannot be read as a {self.format} bag: {exc}") from None
        self.reader = reader
        self.topics = {c.topic: _Topic(c.topic, c.msgtype, 0) for c in reader.connections}
        for c in reader.connections:
            self.topics[c.topic].count += c.msgcount

    def _ros2_format(self) -> str:
        p = self.path
        if p.is_dir():
            kinds = {f.suffix for f in p.iterdir()}
            return "ros2-mcap" if ".mcap" in kinds else "ros2-sqlite3" if ".db3" in kinds else "ros2"
        return {".mcap": "mcap", ".db3": "ros2-sqlite3"}.get(p.suffix, f"unknown ({p.suffix or 'no suffix'})")

    def close(self) -> None:
        if self.reader is not None:
            self.reader.close()

    def messages(self, topics) -> Iterator[tuple[str, str, int, bytes]]:
        """Raw messages of `topics` in log-time order, until the end or the first unreadable part."""
        if self.salvage is not None:
            yield from self.salvage.messages(topics)
            return
        conns = [c for c in self.reader.connections if c.topic in set(topics)]
        if not conns:
            return
        n, last = 0, None
        try:
            for c, t, raw in self.reader.messages(connections=conns):
                n, last = n + 1, t
                yield c.topic, c.msgtype, t, raw
        except Exception as exc:  # noqa: BLE001 - any reader failure ends the bag, not the program
            where = "at the start" if last is None else f"after {n} messages (log time {last / 1e9:.3f} s)"
            self.problems.add(f"{self.path.name}: reading stopped {where}: {type(exc).__name__}: {exc}")

    def deserialize(self, raw: bytes, msgtype: str):
        try:
            if self.salvage is not None:
                return self.salvage.deserialize(raw, msgtype)
            return self.reader.deserialize(raw, msgtype)
        except Exception as exc:  # noqa: BLE001 - one bad message is skipped, not fatal
            self.problems.add(f"{msgtype} message could not be decoded ({type(exc).__name__}: {exc}); such messages are skipped")
            return None


class _McapSalvage:
    """A linear read of an MCAP file whose footer or index is gone (a recording cut short)."""

    ros1 = False

    def __init__(self, path: Path, problems: Problems):
        from rosbags.typesys import Stores, get_typestore

        self.path, self.problems = path, problems
        self.store = get_typestore(Stores.ROS1_NOETIC if self.ros1 else Stores.ROS2_HUMBLE)
        self.topics: dict[str, _Topic] = {}
        self._types: dict[int, tuple[str, str]] = {}
        for _ in self._records(None, count_only=True):
            pass

    def _records(self, topics, count_only=False):
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        schemas: dict[int, str] = {}
        with open(self.path, "rb") as stream:
            try:
                for rec in StreamReader(stream, emit_chunks=False, validate_crcs=True).records:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec.name
                        if rec.encoding == "ros2msg" and rec.name not in self.store.types:
                            self._register(rec.name, rec.data.decode())
                    elif isinstance(rec, Channel):
                        self._types[rec.id] = (rec.topic, schemas.get(rec.schema_id, ""))
                        self.topics.setdefault(rec.topic, _Topic(rec.topic, schemas.get(rec.schema_id, ""), 0))
                    elif isinstance(rec, Message) and rec.channel_id in self._types:
                        topic, msgtype = self._types[rec.channel_id]
                        if count_only:
                            self.topics[topic].count += 1
                        elif topic in topics:
                            yield topic, msgtype, rec.log_time, rec.data
            except Exception as exc:  # noqa: BLE001 - the damage is where the salvage ends
                if count_only:
                    why = "the file ends mid-record (cut short)" if type(exc).__name__ == "EndOfFile" else f"{type(exc).__name__}: {exc}"
                    self.problems.add(f"{self.path.name}: read up to a damaged record, the rest is lost: {why}")

    def _register(self, name: str, text: str) -> None:
        from rosbags.typesys import get_types_from_msg

        try:
            self.store.register(get_types_from_msg(text, name))
        except Exception as exc:  # noqa: BLE001
            self.problems.add(f"message definition of {name} unreadable ({exc})")

    def messages(self, topics):
        yield from self._records(set(topics))

    def deserialize(self, raw: bytes, msgtype: str):
        return self.store.deserialize_cdr(raw, msgtype)


class _Ros1Salvage(_McapSalvage):
    """A linear read of a ROS 1 bag without a usable index (recorder killed, file cut short):
    chunk after chunk, with rosbags' record parser and decompressors, up to the damage."""

    ros1 = True

    def _records(self, topics, count_only=False):
        import io

        from rosbags.rosbag1.reader import (
            Header,
            RecordType,
            decompressors,
            read_bytes,
            read_uint32,
        )

        with open(self.path, "rb") as src:
            try:
                if src.read(13) != b"#ROSBAG V2.0\n":
                    raise ValueError("not a ROS 1 (V2.0) bag")
                while src.peek(1) if hasattr(src, "peek") else True:
                    header = Header.read(src)
                    data = read_bytes(src, read_uint32(src))
                    if header.get_uint8("op") != RecordType.CHUNK:
                        continue  # bag header, index and connection summaries: chunks repeat what is needed
                    chunk = io.BytesIO(decompressors[header.get_string("compression")](data))
                    while chunk.tell() < len(chunk.getbuffer()):
                        rec = Header.read(chunk)
                        body = read_bytes(chunk, read_uint32(chunk))
                        op, conn = rec.get_uint8("op"), rec.get_uint32("conn")
                        if op == RecordType.CONNECTION and conn not in self._types:
                            self._connection(conn, rec, Header.read(io.BytesIO(len(body).to_bytes(4, "little") + body)))
                        elif op == RecordType.MSGDATA and conn in self._types:
                            topic, msgtype = self._types[conn]
                            if count_only:
                                self.topics[topic].count += 1
                            elif topic in topics:
                                yield topic, msgtype, rec.get_time("time"), body
            except Exception as exc:  # noqa: BLE001 - the damage is where the salvage ends
                if count_only:
                    cut = src.tell() >= self.path.stat().st_size
                    why = "the file ends mid-record (cut short)" if cut else f"{type(exc).__name__}: {exc}"
                    self.problems.add(f"{self.path.name}: read up to a damaged record, the rest is lost: {why}")

    def _connection(self, conn: int, rec, info) -> None:
        from rosbags.rosbag1.reader import normalize
        from rosbags.typesys.msg import normalize_msgtype

        topic, msgtype = normalize(rec.get_string("topic")), normalize_msgtype(info.get_string("type"))
        self._types[conn] = (topic, msgtype)
        self.topics.setdefault(topic, _Topic(topic, msgtype, 0))
        if msgtype not in self.store.types:
            self._register(msgtype, info.get_string("message_definition"))

    def deserialize(self, raw: bytes, msgtype: str):
        return self.store.deserialize_ros1(raw, msgtype)


def _choose(bag: _Bag, role: str, given: str | None, problems: Problems) -> str | None:
    """The topic for `role`: the given name (checked) or the busiest topic of the role's type."""
    msgtype = ROLES[role]
    of_type = sorted((t for t in bag.topics.values() if t.type == msgtype), key=lambda t: -t.count)
    if given is not None:
        if given not in bag.topics:
            have = ", ".join(t.name for t in of_type) or f"none of type {msgtype}"
            raise InputError(f"{role}_topic", given, f"not in the bag; {msgtype} topics: {have}")
        if bag.topics[given].type != msgtype:
            raise InputError(f"{role}_topic", given, f"is {bag.topics[given].type}, not {msgtype}")
        return given
    if not of_type:
        return None
    if len(of_type) > 1:
        problems.add(f"several {msgtype} topics ({', '.join(t.name for t in of_type)}); using {of_type[0].name} "
                     f"(choose another with {role}_topic)")
    return of_type[0].name


# ---------------------------------------------------------------- message -> aerotraj


def _stamp(msg, log_ns: int) -> float:
    s = msg.header.stamp
    return (s.sec * 10**9 + s.nanosec) / 1e9 if (s.sec or s.nanosec) else log_ns / 1e9


def gps_fix(msg, log_ns: int) -> GpsFix:
    """A NavSatFix as a GpsFix; the 1-sigma figures from the covariance where it is known."""
    c = np.asarray(msg.position_covariance, float)
    known = int(msg.position_covariance_type) > 0 and np.isfinite(c).all() and c[0] >= 0 and c[4] >= 0 and c[8] >= 0
    extra = {"std_h": math.sqrt((c[0] + c[4]) / 2), "std_v": math.sqrt(c[8])} if known else {}
    return GpsFix(_stamp(msg, log_ns), float(msg.latitude), float(msg.longitude), float(msg.altitude),
                  status=int(msg.status.status), **extra)


def imu_row(msg, log_ns: int) -> list[float]:
    a, w = msg.linear_acceleration, msg.angular_velocity
    return [_stamp(msg, log_ns), a.x, a.y, a.z, w.x, w.y, w.z]


def _matrix(translation, rotation) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([rotation.x, rotation.y, rotation.z, rotation.w]).as_matrix()
    T[:3, 3] = [translation.x, translation.y, translation.z]
    return T


class _TfTree:
    """parent <- child transforms from tf messages; the mount is the chain base <- sensor."""

    def __init__(self):
        self.parent: dict[str, tuple[str, np.ndarray]] = {}

    def add(self, msg) -> None:
        for ts in msg.transforms:
            child = ts.child_frame_id.lstrip("/")
            self.parent[child] = (ts.header.frame_id.lstrip("/"), _matrix(ts.transform.translation, ts.transform.rotation))

    def mount(self, base: str, sensor: str) -> np.ndarray | None:
        T, frame, seen = np.eye(4), sensor.lstrip("/"), set()
        while frame != base:
            if frame not in self.parent or frame in seen:
                return None
            seen.add(frame)
            frame, step = self.parent[frame]
            T = step @ T
        return T


def _azimuth_columns(points: np.ndarray, ring: np.ndarray, columns: int | None) -> tuple[np.ndarray | None, int | None]:
    """Column index of each point from its azimuth (CCW from x, as the simulator counts them)."""
    az = np.mod(np.arctan2(points[:, 1], points[:, 0]).astype(np.float64), 2 * np.pi)
    if columns is None:
        steps = []
        for r in np.unique(ring):
            a = np.sort(az[ring == r])
            d = np.diff(a)
            steps.append(d[d > 1e-6])
        steps = np.concatenate(steps) if steps else np.zeros(0)
        if len(steps) < 8:
            return None, None
        columns = int(round(2 * np.pi / float(np.median(steps))))
    col = np.rint(az * (columns / (2 * np.pi))).astype(np.int64) % columns
    return col.astype(np.uint16), columns


def cloud_frame(cloud: Cloud, seq: int, t: float, columns: int | None = None) -> tuple[dict | None, int | None]:
    """Frame fields (points, ring, column, intensity) from a decoded cloud (None when it has no xyz),
    and the azimuth bin count used for an unorganised cloud (measured when `columns` is None)."""
    f = cloud.fields
    if not {"x", "y", "z"} <= f.keys():
        return None, columns
    pts = np.column_stack([f["x"], f["y"], f["z"]]).astype(np.float32)
    ok = np.isfinite(pts).all(axis=1) & (pts != 0).any(axis=1)
    idx = np.flatnonzero(ok)
    ring = column = None
    if cloud.organised:
        ring = (f["ring"][idx] if "ring" in f else idx // cloud.width).astype(np.uint16)
        column = (idx % cloud.width).astype(np.uint16)
    elif "ring" in f:
        ring = f["ring"][idx].astype(np.uint16)
        if "column" in f:  # aerotraj's own recordings carry it
            column = f["column"][idx].astype(np.uint16)
        else:
            column, columns = _azimuth_columns(pts[idx], ring, columns)
    intensity = f["intensity"][idx].astype(np.float32) if "intensity" in f else None
    return {"seq": seq, "t": t, "points": pts[idx], "ring": ring, "column": column, "intensity": intensity}, columns


# ---------------------------------------------------------------- reading frames


def read_bag(path, lidar_topic: str | None = None, gps_topic: str | None = None, imu_topic: str | None = None, *,
             lidar: str | None = None, base_frame: str = "base_link", problems: Problems | None = None) -> Iterator[Frame]:
    """The bag's LiDAR clouds as Frames, in log-time order (see the module docstring).

    `lidar`: a LiDAR preset name (aerotraj.lidar.preset) for the sensor name and the azimuth
    binning of unorganised clouds. `problems` collects what was skipped and why.
    Raises InputError when the bag cannot be opened at all or has no PointCloud2 topic.
    """
    problems = Problems() if problems is None else problems
    spec = None
    if lidar is not None:
        from aerotraj.lidar import preset

        spec = preset(lidar)
    bag = _Bag(path, problems)
    try:
        topics = {role: _choose(bag, role, given, problems)
                  for role, given in (("lidar", lidar_topic), ("gps", gps_topic), ("imu", imu_topic))}
        if topics["lidar"] is None:
            raise InputError("bag", str(path), f"has no {POINTCLOUD2} topic (topics: {', '.join(bag.topics) or 'none'})")
        for role in ("gps", "imu"):
            if topics[role] is None:
                problems.add(f"no {ROLES[role]} topic: frames carry no {role.upper()} data")
        tf_topics = [t for t in ("/tf_static", "/tf") if t in bag.topics and bag.topics[t].type == TF]
        yield from _frames(bag, topics, tf_topics, spec, base_frame, problems)
    finally:
        bag.close()


def _frames(bag: _Bag, topics: dict, tf_topics: list[str], spec, base_frame: str, problems: Problems) -> Iterator[Frame]:
    columns = spec.horizontal_samples if spec is not None else None
    by_topic = {topics["lidar"]: "lidar", topics["gps"]: "gps", topics["imu"]: "imu", **dict.fromkeys(tf_topics, "tf")}
    by_topic.pop(None, None)
    tree, fix, imu, seq = _TfTree(), None, [], 0
    mounts: dict[str, np.ndarray] = {}
    for topic, msgtype, log_ns, raw in bag.messages(list(by_topic)):
        msg = bag.deserialize(raw, msgtype)
        if msg is None:
            continue
        role = by_topic[topic]
        if role == "gps":
            fix = gps_fix(msg, log_ns)
        elif role == "imu":
            imu.append(imu_row(msg, log_ns))
        elif role == "tf":
            tree.add(msg)
            mounts.clear()
        else:
            cloud = decode_cloud(msg)
            for text in cloud.problems:
                problems.add(f"{topic}: {text}")
            if cloud.unknown:
                problems.add(f"{topic}: fields not used: {', '.join(cloud.unknown)}")
            # The first measured azimuth binning holds for the whole flight.
            got, columns = cloud_frame(cloud, seq, _stamp(msg, log_ns), columns)
            if got is None:
                problems.add(f"{topic}: clouds without x, y, z fields are skipped")
                continue
            if got["column"] is None and got["ring"] is not None:
                problems.add(f"{topic}: too few points to measure the azimuth resolution; column left empty")
            frame_id = msg.header.frame_id.lstrip("/")
            if frame_id not in mounts:
                m = tree.mount(base_frame, frame_id) if frame_id else None
                if m is None:
                    problems.add(f"no tf from {base_frame} to the LiDAR frame {frame_id or '(empty)'}: mount is identity")
                mounts[frame_id] = np.eye(4) if m is None else m
            yield Frame(**got, gps=fix, imu=np.array(imu, float).reshape(-1, 7), mount=mounts[frame_id].copy(),
                        sensor=spec.name if spec is not None else (frame_id or topic))
            imu, seq = [], seq + 1


# ---------------------------------------------------------------- inspecting


@dataclass
class TopicInfo:
    name: str
    type: str
    count: int
    rate_hz: float | None
    first: float | None
    last: float | None


@dataclass
class BagInfo:
    """What `aerotraj info` shows: topics, rates, duration, GPS fix quality, what is missing and why."""

    path: str
    format: str
    start: float | None
    end: float | None
    duration: float
    topics: list[TopicInfo]
    lidar_topic: str | None
    gps_topic: str | None
    imu_topic: str | None
    cloud: dict = field(default_factory=dict)
    gps: dict = field(default_factory=dict)
    mount: list | None = None
    missing: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def to_dict(self) -> dict:
        return asdict(self)


def inspect_bag(path, lidar_topic: str | None = None, gps_topic: str | None = None, imu_topic: str | None = None,
                base_frame: str = "base_link") -> BagInfo:
    """Read the whole bag once (raw, so it also finds damage) and summarise it."""
    problems = Problems()
    bag = _Bag(path, problems)
    try:
        chosen = {role: _choose(bag, role, given, problems)
                  for role, given in (("lidar", lidar_topic), ("gps", gps_topic), ("imu", imu_topic))}
        times: dict[str, list[int]] = {name: [] for name in bag.topics}
        fixes: list[tuple[GpsFix, int]] = []
        cloud_info: dict = {}
        tree = _TfTree()
        frame_id = None
        for topic, msgtype, log_ns, raw in bag.messages(list(bag.topics)):
            times[topic].append(log_ns)
            if topic == chosen["gps"]:
                msg = bag.deserialize(raw, msgtype)
                if msg is not None:
                    fixes.append((gps_fix(msg, log_ns), int(msg.position_covariance_type)))
            elif msgtype == TF and topic in ("/tf_static", "/tf"):
                msg = bag.deserialize(raw, msgtype)
                if msg is not None:
                    tree.add(msg)
            elif topic == chosen["lidar"] and not cloud_info:
                msg = bag.deserialize(raw, msgtype)
                if msg is not None:
                    cloud_info, frame_id = _describe_cloud(decode_cloud(msg)), msg.header.frame_id
                    for text in cloud_info["problems"]:
                        problems.add(f"{topic}: {text}")
        topics = []
        for name, t in bag.topics.items():
            ts = times[name]
            rate = (len(ts) - 1) / ((ts[-1] - ts[0]) * 1e-9) if len(ts) > 1 and ts[-1] > ts[0] else None
            topics.append(TopicInfo(name, t.type, len(ts), rate, ts[0] * 1e-9 if ts else None, ts[-1] * 1e-9 if ts else None))
            if len(ts) < t.count:
                problems.add(f"{name}: {len(ts)} of the {t.count} messages the index lists could be read")
        all_t = [x for ts in times.values() for x in ts]
        start, end = (min(all_t) * 1e-9, max(all_t) * 1e-9) if all_t else (None, None)
        missing = []
        if chosen["lidar"] is None:
            missing.append(f"LiDAR: no {POINTCLOUD2} topic, so there are no frames")
        elif cloud_info and not cloud_info["frames"]:
            missing.append(f"LiDAR: {chosen['lidar']} clouds lack x, y, z, so there are no frames")
        if chosen["gps"] is None:
            missing.append(f"GPS: no {NAVSATFIX} topic, so drift cannot be checked against GPS and the model has no geographic anchor")
        if chosen["imu"] is None:
            missing.append(f"IMU: no {IMU} topic, so odometry runs on LiDAR alone")
        mount = tree.mount(base_frame, frame_id.lstrip("/")) if frame_id else None
        if chosen["lidar"] is not None and mount is None:
            missing.append(f"mount: no tf {base_frame} <- {frame_id or 'LiDAR frame'}, so the LiDAR is taken to sit at {base_frame}")
        return BagInfo(
            str(path), bag.format, start, end, (end - start) if all_t else 0.0, topics,
            chosen["lidar"], chosen["gps"], chosen["imu"], cloud_info, _gps_quality(fixes),
            None if mount is None else mount.tolist(), missing, list(problems),
        )
    finally:
        bag.close()


def _describe_cloud(cloud: Cloud) -> dict:
    return {
        "layout": cloud.layout, "height": cloud.height, "width": cloud.width, "organised": cloud.organised,
        "fields": list(cloud.fields), "unknown_fields": cloud.unknown, "problems": list(cloud.problems),
        "frames": {"x", "y", "z"} <= cloud.fields.keys(),
    }


_COVARIANCE_TYPES = {0: "unknown", 1: "approximated", 2: "diagonal known", 3: "known"}


def _gps_quality(fixes: list[tuple[GpsFix, int]]) -> dict:
    if not fixes:
        return {}
    valid = [f for f, _ in fixes if f.valid]
    known = [(f, c) for f, c in fixes if c > 0 and f.valid]
    status = Counter(f.status for f, _ in fixes)
    return {
        "fixes": len(fixes),
        "fraction_with_fix": len(valid) / len(fixes),
        "status_counts": {str(k): v for k, v in sorted(status.items())},
        "covariance_types": sorted({_COVARIANCE_TYPES.get(c, str(c)) for _, c in fixes}),
        "mean_std_h": float(np.mean([f.std_h for f, _ in known])) if known else None,
        "mean_std_v": float(np.mean([f.std_v for f, _ in known])) if known else None,
        "mean_covariance_h": float(np.mean([f.std_h**2 for f, _ in known])) if known else None,
        "mean_covariance_v": float(np.mean([f.std_v**2 for f, _ in known])) if known else None,
    }


# ---------------------------------------------------------------- writing (tests, exporting simulated flights)


def write_bag(path, frames, *, layout="ouster", storage: str = "mcap", shape: tuple[int, int] | None = None,
              lidar_topic: str = "/points", gps_topic: str | None = "/gps/fix", imu_topic: str | None = "/imu/data",
              frame_id: str = "lidar", base_frame: str = "base_link") -> Path:
    """Write Frames as a ROS bag the way a drone's drivers would have recorded them.

    `path` ending in .bag gives a ROS 1 bag, anything else a rosbag2 folder (`storage` "mcap" or
    "sqlite3"). `layout` (a name in layouts.LAYOUTS or a Layout): "ouster" (organised `shape` = beams x columns, default from the frame's
    LiDAR preset or its largest ring/column; needs ring and column) or "velodyne" (unorganised,
    valid returns only). The first frame's mount goes to /tf_static; per frame the IMU rows, a
    NavSatFix when the fix changed, then the cloud, each logged at its own stamp.
    """
    from rosbags.rosbag1 import Writer as Writer1
    from rosbags.rosbag2 import StoragePlugin
    from rosbags.rosbag2 import Writer as Writer2
    from rosbags.typesys import Stores, get_typestore

    from aerotraj.ingest.layouts import LAYOUTS, Layout

    if not isinstance(layout, Layout) and layout not in LAYOUTS:
        raise InputError("layout", layout, f"known layouts: {', '.join(LAYOUTS)}")
    if storage not in ("mcap", "sqlite3"):
        raise InputError("storage", storage, "must be mcap or sqlite3")
    path = Path(path)
    ros1 = path.suffix == ".bag"
    store = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    if TF not in store.types:  # the Noetic store lacks tf2_msgs; its definition is one line
        from rosbags.typesys import get_types_from_msg

        store.register(get_types_from_msg("geometry_msgs/TransformStamped[] transforms", TF))
    serialize = store.serialize_ros1 if ros1 else store.serialize_cdr
    T = store.types
    writer = Writer1(path) if ros1 else Writer2(path, version=9, storage_plugin=StoragePlugin[storage.upper()])
    lay = layout if isinstance(layout, Layout) else LAYOUTS[layout]
    counts: Counter = Counter()

    def header(t: float, frame: str, topic: str):
        ns = int(round(t * 1e9))
        stamp = T["builtin_interfaces/msg/Time"](ns // 10**9, ns % 10**9)
        counts[topic] += 1
        return T["std_msgs/msg/Header"](counts[topic] - 1, stamp, frame) if ros1 else T["std_msgs/msg/Header"](stamp, frame)

    writer.open()
    try:
        conns = {}

        def put(topic: str, msgtype: str, t: float, msg) -> None:
            if topic not in conns:
                extra = {"latching": 1} if ros1 and topic == "/tf_static" else {}
                conns[topic] = writer.add_connection(topic, msgtype, typestore=store, **extra)
            writer.write(conns[topic], int(round(t * 1e9)), bytes(serialize(msg, msgtype)))

        V3, Q = T["geometry_msgs/msg/Vector3"], T["geometry_msgs/msg/Quaternion"]
        no_orientation = np.zeros(9)
        no_orientation[0] = -1.0  # REP 145: orientation not provided
        last_fix = None
        for k, f in enumerate(frames):
            if k == 0:
                from scipy.spatial.transform import Rotation

                q = Rotation.from_matrix(f.mount[:3, :3]).as_quat()
                tr = T["geometry_msgs/msg/Transform"](V3(*map(float, f.mount[:3, 3])), Q(*map(float, q)))
                tfs = [T["geometry_msgs/msg/TransformStamped"](header(f.t, base_frame, "tf"), frame_id, tr)]
                put("/tf_static", TF, f.t, T[TF](tfs))
            for row in f.imu if imu_topic else ():
                put(imu_topic, IMU, row[0], T[IMU](header(row[0], base_frame, imu_topic), Q(0.0, 0.0, 0.0, 1.0), no_orientation,
                                                   V3(*map(float, row[4:7])), np.zeros(9), V3(*map(float, row[1:4])), np.zeros(9)))
            if gps_topic and f.gps is not None and f.gps is not last_fix:
                g = last_fix = f.gps
                cov = np.diag([g.std_h**2, g.std_h**2, g.std_v**2]).reshape(9)
                status = T["sensor_msgs/msg/NavSatStatus"](g.status, 1)
                put(gps_topic, NAVSATFIX, g.t, T[NAVSATFIX](header(g.t, "gps", gps_topic), status, g.lat, g.lon, g.alt, cov, 2))
            height, width, data = _pack(f, lay, shape)
            fields, step, blob = data
            PF = T["sensor_msgs/msg/PointField"]
            msg = T[POINTCLOUD2](header(f.t, frame_id, lidar_topic), height, width, [PF(n, o, d, 1) for n, o, d in fields],
                                 False, step, step * width, np.frombuffer(blob, np.uint8), lay.name == "velodyne")
            put(lidar_topic, POINTCLOUD2, f.t, msg)
    finally:
        writer.close()
    return path


def _pack(f: Frame, lay, shape):
    from aerotraj.ingest.layouts import encode_cloud

    pts = f.points
    intensity = f.intensity if f.intensity is not None else np.zeros(len(pts), np.float32)
    if not lay.organised:
        cols = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2], "intensity": intensity}
        if f.ring is not None:
            cols["ring"] = f.ring
        return 1, len(pts), encode_cloud(lay, cols)
    if f.ring is None or f.column is None:
        raise InputError("frame.ring", None, f"the {lay.name} layout is organised: frames need ring and column")
    if shape is None:
        from aerotraj.lidar import preset

        try:
            spec = preset(f.sensor)
            shape = (spec.beams, spec.horizontal_samples)
        except InputError:
            shape = (int(f.ring.max()) + 1, int(f.column.max()) + 1)
    h, w = shape
    cell = np.asarray(f.ring, np.int64) * w + np.asarray(f.column, np.int64)
    grid = {name: np.zeros(h * w, np.float32) for name in ("x", "y", "z", "intensity")}
    for i, name in enumerate("xyz"):
        grid[name][cell] = pts[:, i]
    grid["intensity"][cell] = intensity
    grid["ring"] = np.repeat(np.arange(h), w)  # the driver sets the ring of empty cells too
    rng = np.zeros(h * w, np.uint32)
    rng[cell] = np.rint(np.linalg.norm(pts.astype(np.float64), axis=1) * 1000)
    grid["range"] = rng
    return h, w, encode_cloud(lay, grid)
