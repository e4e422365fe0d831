"""sensor_msgs/PointCloud2 point layouts: the LiDAR ROS drivers', decoding any layout, and per-point times.

A PointCloud2 is a byte blob with a field table (name, offset, datatype, count) and a point step.
The drivers this module knows (each table checked against the driver's source):

* **Ouster** (`ouster_ros`, `ouster_ros::Point` in os_point.h, EIGEN_ALIGN16, point_step 48): x y z
  float32 at 0/4/8 (PCL's 16-byte point), intensity float32 @16, t uint32 @20 (ns since the stamp,
  the scan's first column), reflectivity uint16 @24, ring uint16 @26 (uint8 in older drivers),
  ambient uint16 @28, range uint32 @32 (mm). Organised: height = beams, width = columns, zeros
  where there was no return.
* **Velodyne** (`velodyne_pointcloud` PointcloudXYZIRT, fields packed by setPointCloud2Fields,
  point_step 22): x y z intensity float32 @0/4/8/12, ring uint16 @16, time float32 @18 (s relative
  to the stamp: `RawData::unpack` subtracts the scan's stamp, its last packet's unless the driver's
  `timestamp_first_packet`, so times are <= 0 by default). Unorganised (height 1), or organised
  rings x columns with NaN for no return.
* **Hesai** (`HesaiLidar_ROS_2.0`, source_driver_ros2.hpp `ToRosMsg`, fields packed by
  addPointField, point_step 26): x y z intensity float32 @0/4/8/12, ring uint16 @16, timestamp
  float64 @18 (absolute s); stamp = the frame's start. Unorganised, valid returns only.
* **Robosense** (`rslidar_sdk`, source_pointcloud_ros.hpp `toRosMsg`, POINT_TYPE_XYZIRT, packed by
  addPointField): the same table as Hesai's, timestamp absolute s; stamp = the last point's time
  (rs_driver `ts_first_point` false) or the first's.
* **Livox** (`livox_ros_driver2`, lddc.cpp `InitPointcloud2MsgHeader`, `LivoxPointXyzrtlt` under
  `#pragma pack(1)`, point_step 26): x y z intensity float32 @0/4/8/12, tag uint8 @16, line uint8
  @17, timestamp float64 @18 (absolute ns: each point's `offset_time`, base time included); stamp =
  the packet's base time. Its custom format (livox_ros_driver2/CustomMsg) gives each CustomPoint an
  `offset_time` uint32 (ns after `timebase`, which is the stamp); a PointCloud2 carrying those
  points (`LIVOX_CUSTOM`: offset_time uint32 @0, x y z float32 @4/8/12, reflectivity tag line
  uint8 @16/17/18, point_step 19, the message's field order) reads with them.

Per-point times (`TIME_FIELDS`, the first present wins): t (ns after the stamp), time (s relative),
offset_time (ns after the stamp), timestamp (absolute; ns in the Livox layout, s otherwise). Absolute
times become offsets from the header stamp. `point_times` refuses nonsense (NaN or inf, a negative
count from the start, times more than three sweeps from the stamp or spanning more) with an
InputError naming the field and the value.

`decode_cloud` reads any layout through a NumPy structured dtype built from the message's own
field table (so unaligned and big-endian clouds read too) and names what it could not use.
`encode_cloud` packs points into a layout; the tests and `aerotraj.ingest.bagwrite.write_bag` use it.
Written by hand because the only PointCloud2 (de)serialisers (`sensor_msgs_py`, `ros_numpy`) need
a ROS install; rosbags gives us the message, not its point blob.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from aerotraj.errors import InputError

# sensor_msgs/PointField datatypes -> NumPy type (without byte order)
POINTFIELD_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
# Fields this package uses; everything else in a cloud is reported and skipped.
KNOWN_FIELDS = {"x", "y", "z", "intensity", "ring", "column", "t", "time", "timestamp", "offset_time", "reflectivity",
                "ambient", "range", "noise"}
DEFAULT_SWEEP = 0.1  # s: one revolution at 10 Hz, every driver's default rate, when no LiDAR preset is given


@dataclass(frozen=True)
class Layout:
    """A driver's point layout: (name, offset, PointField datatype) per field, and the point step."""

    name: str
    fields: tuple[tuple[str, int, int], ...]
    point_step: int
    organised: bool

    @property
    def dtype(self) -> np.dtype:
        return np.dtype({
            "names": [f[0] for f in self.fields],
            "formats": ["<" + POINTFIELD_TYPES[f[2]] for f in self.fields],
            "offsets": [f[1] for f in self.fields],
            "itemsize": self.point_step,
        })


OUSTER = Layout(
    "ouster",
    (("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("intensity", 16, FLOAT32), ("t", 20, UINT32),
     ("reflectivity", 24, UINT16), ("ring", 26, UINT16), ("ambient", 28, UINT16), ("range", 32, UINT32)),
    48, True,
)
OUSTER_LEGACY = Layout(  # ouster_ros before 0.10: ring is uint8 (the byte at 27 is padding)
    "ouster-legacy", tuple((n, o, UINT8 if n == "ring" else d) for n, o, d in OUSTER.fields), 48, True,
)
VELODYNE = Layout(
    "velodyne",
    (("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("intensity", 12, FLOAT32), ("ring", 16, UINT16),
     ("time", 18, FLOAT32)),
    22, False,
)
_XYZI = (("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("intensity", 12, FLOAT32))
HESAI = Layout("hesai", _XYZI + (("ring", 16, UINT16), ("timestamp", 18, FLOAT64)), 26, False)
ROBOSENSE = Layout("robosense", HESAI.fields, 26, False)
LIVOX = Layout("livox", _XYZI + (("tag", 16, UINT8), ("line", 17, UINT8), ("timestamp", 18, FLOAT64)), 26, False)
LIVOX_CUSTOM = Layout(
    "livox-custom",
    (("offset_time", 0, UINT32), ("x", 4, FLOAT32), ("y", 8, FLOAT32), ("z", 12, FLOAT32), ("reflectivity", 16, UINT8),
     ("tag", 17, UINT8), ("line", 18, UINT8)),
    19, False,
)
XYZI = Layout("xyzi", (("x", 0, FLOAT32), ("y", 4, FLOAT32), ("z", 8, FLOAT32), ("intensity", 16, FLOAT32)), 32, False)  # pcl::PointXYZI: no time
LAYOUTS = {layout.name: layout for layout in (OUSTER, OUSTER_LEGACY, VELODYNE, HESAI, ROBOSENSE, LIVOX, LIVOX_CUSTOM, XYZI)}


def identify(names) -> str:
    """Which driver a field table looks like: 'ouster', 'velodyne', 'livox', 'livox-custom',
    'hesai/robosense' (one table) or 'generic'."""
    names = set(names)
    if not {"x", "y", "z"} <= names:
        return "generic"
    if {"t", "reflectivity", "ring"} <= names:
        return "ouster"
    if {"ring", "time"} <= names:
        return "velodyne"
    if {"tag", "line"} <= names:
        return "livox-custom" if "offset_time" in names else "livox" if "timestamp" in names else "generic"
    if {"ring", "timestamp"} <= names:
        return "hesai/robosense"
    return "generic"


@dataclass(frozen=True)
class TimeField:
    """How a point field gives each point's time: counts per second, and whether it is absolute
    (time of day) or counted from the sweep's start (so never negative)."""

    name: str
    per_second: float
    absolute: bool = False
    from_start: bool = False

    @property
    def meaning(self) -> str:
        unit = "ns" if self.per_second == 1e9 else "s"
        return f"{unit}, absolute" if self.absolute else f"{unit} after the stamp" if self.from_start else f"{unit} relative to the stamp"


TIME_FIELDS = (TimeField("t", 1e9, from_start=True), TimeField("time", 1.0), TimeField("offset_time", 1e9, from_start=True),
               TimeField("timestamp", 1.0, absolute=True))


def time_field(cloud: "Cloud") -> TimeField | None:
    """The cloud's per-point time field (TIME_FIELDS order), None when it has none."""
    for tf in TIME_FIELDS:
        if tf.name in cloud.fields:
            if tf.name == "timestamp" and cloud.layout == "livox":
                return TimeField("timestamp", 1e9, absolute=True)
            return tf
    return None


def point_times(cloud: "Cloud", idx: np.ndarray, stamp_ns: int, sweep: float = DEFAULT_SWEEP) -> np.ndarray | None:
    """Times (float64 s relative to the header stamp `stamp_ns`) of the points `idx`, None when the
    cloud has no time field; InputError naming the field and the value when they are nonsense."""
    tf = time_field(cloud)
    if tf is None:
        return None
    raw = cloud.fields[tf.name][idx]
    v = raw.astype(np.float64)
    sec, nsec = divmod(int(stamp_ns), 10**9)
    if tf.absolute and tf.per_second == 1e9:
        rel = ((v - float(sec * 10**9)) - nsec) / 1e9  # exact for whole ns
    elif tf.absolute:
        rel = (v - sec) - nsec / 1e9
    else:
        rel = v / tf.per_second
    _check_times(rel, raw, tf, sweep)
    return rel


def _check_times(rel: np.ndarray, raw: np.ndarray, tf: TimeField, sweep: float) -> None:
    field, limit = f"point field {tf.name!r} ({tf.meaning})", 3 * sweep
    if not len(rel):
        return
    bad = ~np.isfinite(rel)
    if bad.any():
        raise InputError(field, float(raw[np.argmax(bad)]), "per-point times must be finite (no NaN or inf)")
    if tf.from_start and rel.min() < 0:
        raise InputError(field, raw[np.argmin(rel)].item(), "counts from the sweep's start, so it cannot be negative")
    far = int(np.argmax(np.abs(rel)))
    if abs(rel[far]) > limit:
        raise InputError(field, raw[far].item(), f"lies {rel[far]:.6g} s from the header stamp, more than three sweeps "
                                                 f"({limit:g} s; give the LiDAR preset if its sweep is longer)")
    if rel.max() - rel.min() > limit:
        raise InputError(field, f"{rel.min():.6g} .. {rel.max():.6g} s", f"spans more than three sweeps ({limit:g} s)")


@dataclass
class Cloud:
    """One decoded PointCloud2: every cell (valid or not), row-major when organised."""

    fields: dict[str, np.ndarray]
    height: int
    width: int
    layout: str
    unknown: list[str] = field(default_factory=list)  # fields present but not used
    problems: list[str] = field(default_factory=list)  # why some or all of it could not be read

    @property
    def organised(self) -> bool:
        return self.height > 1


def decode_cloud(msg) -> Cloud:
    """Decode a sensor_msgs/PointCloud2 (any field table). Never raises on a malformed cloud:
    what is wrong goes to `problems` and `fields` lacks what could not be read."""
    names, formats, offsets, problems, unknown = [], [], [], [], []
    order = ">" if msg.is_bigendian else "<"
    for f in msg.fields:
        code = POINTFIELD_TYPES.get(int(f.datatype))
        if code is None:
            problems.append(f"field {f.name!r} has unknown datatype {f.datatype}")
            continue
        if f.name in names:
            problems.append(f"field {f.name!r} appears twice; the first is used")
            continue
        if f.name not in KNOWN_FIELDS:
            unknown.append(f.name)
        names.append(f.name)
        formats.append((order + code, (int(f.count),)) if int(f.count) > 1 else order + code)
        offsets.append(int(f.offset))
    height, width, step = int(msg.height), int(msg.width), int(msg.point_step)
    n = height * width
    data = np.asarray(msg.data, np.uint8)
    layout = identify(names)
    try:
        dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    except (ValueError, TypeError) as exc:
        return Cloud({}, height, width, layout, unknown, problems + [f"field table does not fit point_step {step}: {exc}"])
    row_step = int(msg.row_step) or width * step
    if height > 0 and len(data) < (height - 1) * row_step + width * step:
        return Cloud({}, height, width, layout, unknown,
                     problems + [f"data holds {len(data)} bytes, {height} x {width} points of {step} need more"])
    if row_step != width * step:  # rows padded: gather them into one contiguous blob
        data = np.concatenate([data[r * row_step: r * row_step + width * step] for r in range(height)]) if n else data[:0]
    rec = np.frombuffer(data.tobytes(), dtype=dtype, count=n)
    fields = {name: rec[name].astype(rec[name].dtype.newbyteorder("=")) for name in names}
    missing = [c for c in "xyz" if c not in fields]
    if missing:
        problems.append(f"no {'/'.join(missing)} field (fields: {', '.join(names) or 'none'})")
    return Cloud(fields, height, width, layout, unknown, problems)


def encode_cloud(layout: Layout, columns: dict[str, np.ndarray]) -> tuple[list[tuple[str, int, int]], int, bytes]:
    """Pack per-point arrays into `layout`: (field table, point_step, data). Missing fields are zero."""
    n = len(next(iter(columns.values())))
    rec = np.zeros(n, layout.dtype)
    for name, values in columns.items():
        if name not in rec.dtype.names:
            raise KeyError(f"layout {layout.name} has no field {name!r}")
        rec[name] = values
    return list(layout.fields), layout.point_step, rec.tobytes()
