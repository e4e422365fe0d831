"""The compressed-frame format: header, profiles, codec registry, and `encode` / `decode`.

Every payload starts with a self-describing, versioned header (little-endian)::

    magic "ATPC" | version u8 | codec id u8 | profile id u8 | flags u8 (1 intensity, 2 organised, 4 point times)
    point count u32 | quantisation step f64 (metres; 0 = float32 kept exactly)
    beams u16 | columns u16 | geometry crc32 u32 | sensor name (u8 length + ASCII)
    body length u32 | crc32 u32 (of everything before it, then the body) | body
    body = the codec's own bytes | intensity (flag 1) | point times (flag 4; aerotraj.compress.times)

The sensor geometry needed to rebuild points from ranges is the LiDAR preset's name plus a crc32 of
its beam elevations and column count (`geometry_checksum`), so a decoder with a different
definition of the preset refuses the frame instead of rebuilding wrong points. The crc32 covers
the header and the body (a changed `step` byte would otherwise rescale every range silently), so
corrupted bytes fail fast and clearly; version 1 payloads (old session logs), whose crc covers only
the body, are still read; every size read from the bytes is checked against
`MAX_POINTS` / `MAX_PIXELS` before anything is allocated, and zstd blobs are only inflated to a size
that the format already fixed (`unzstd`). Any failure to decode raises `CodecError` (a ValueError).

A frame with per-point times (`Frame.point_time`) always carries them, in every codec, exactly to
1 ns (bit-exact for whole-nanosecond times) and within ±0.3 s of the stamp (aerotraj.compress.times);
a frame without them decodes with `point_time` None.

Profiles name a rate/error trade-off by the range quantisation step (the point error is at most
half of it), from ``lossless`` (the sensor's range resolution) to ``high``; the steps are in
`PROFILES`. "lossless" is bit-exact on points quantised at LidarSpec.range_resolution (as the
simulator's are). Rates and errors of every codec and profile, against the paper's:
`aerotraj bench compress` (docs/measurements.md, "Compression").

Codecs: ``rangeimage`` (rangeimage.py, the structure-aware one; ANS entropy coder),
``rangeimage-zstd`` (the same with zstd as entropy coder, to show what ANS saves), ``draco`` (draco.py, Google Draco through DracoPy with a grid step chosen for the same RMS
error), ``zstd-float`` (here: zstd over float32 xyz, the generic baseline; exact, so it ignores
the profile).
"""

from __future__ import annotations

import importlib
import math
import struct
import zlib
from dataclasses import dataclass

import numpy as np
import zstandard

from aerotraj.errors import InputError
from aerotraj.frame import Frame
from aerotraj.lidar import LidarSpec, preset

MAGIC = b"ATPC"
VERSION = 2  # 2: the crc covers the header; 1: the body only (still read)
READS = (1, 2)
MAX_POINTS = 1 << 22  # 4.2 M points: a 128-beam x 2048-column frame is 262 k
MAX_PIXELS = 1 << 22
MAX_BODY = 256 << 20  # no frame comes near 256 MiB; a header that says so is lying

FLAG_INTENSITY = 1
FLAG_ORGANISED = 2
FLAG_TIME = 4

_FIXED = struct.Struct("<4sBBBBIdHHIB")
_TAIL = struct.Struct("<II")


class CodecError(ValueError):
    """Bytes that are not a valid compressed frame (truncated, corrupted, unknown version...)."""


@dataclass(frozen=True)
class Profile:
    name: str
    profile_id: int
    range_step: float | None  # metres; None = the sensor's own range resolution (lossless)

    def step(self, spec: LidarSpec | None) -> float:
        if self.range_step is not None:
            return self.range_step
        if spec is None:
            raise InputError("profile", self.name, "lossless needs the frame's sensor (its range resolution)")
        return spec.range_resolution


PROFILES: dict[str, Profile] = {
    p.name: p
    for p in (
        Profile("lossless", 0, None),
        Profile("low", 1, 0.006),
        Profile("medium", 2, 0.016),
        Profile("high", 3, 0.032),
    )
}


def profile(name: str) -> Profile:
    if name not in PROFILES:
        raise InputError("profile", name, f"unknown profile; known: {', '.join(PROFILES)}")
    return PROFILES[name]


@dataclass
class Header:
    codec_id: int
    profile_id: int
    flags: int
    count: int
    step: float
    beams: int = 0
    columns: int = 0
    geometry_crc: int = 0
    sensor: str = ""

    @property
    def organised(self) -> bool:
        return bool(self.flags & FLAG_ORGANISED)

    @property
    def has_intensity(self) -> bool:
        return bool(self.flags & FLAG_INTENSITY)

    @property
    def has_time(self) -> bool:
        return bool(self.flags & FLAG_TIME)

    def pack(self, body: bytes) -> bytes:
        name = self.sensor.encode("ascii")
        head = _FIXED.pack(MAGIC, VERSION, self.codec_id, self.profile_id, self.flags, self.count, self.step,
                           self.beams, self.columns, self.geometry_crc, len(name)) + name + struct.pack("<I", len(body))
        return head + struct.pack("<I", zlib.crc32(body, zlib.crc32(head))) + body

    @classmethod
    def unpack(cls, data: bytes) -> tuple["Header", memoryview]:
        view = memoryview(data)
        if len(view) < _FIXED.size:
            raise CodecError(f"truncated: {len(view)} bytes, a header needs at least {_FIXED.size + _TAIL.size}")
        magic, version, codec_id, profile_id, flags, count, step, beams, columns, gcrc, nlen = _FIXED.unpack_from(view)
        if magic != MAGIC:
            raise CodecError(f"not a compressed frame (magic {bytes(magic)!r}, expected {MAGIC!r})")
        if version not in READS:
            raise CodecError(f"format version {version} is not supported (this decoder reads versions {', '.join(map(str, READS))})")
        if flags & ~(FLAG_INTENSITY | FLAG_ORGANISED | FLAG_TIME):
            raise CodecError(f"unknown header flags {flags:#x}")
        if count > MAX_POINTS:
            raise CodecError(f"point count {count} exceeds the limit {MAX_POINTS}")
        if not (math.isfinite(step) and 0 <= step <= 10.0):
            raise CodecError(f"quantisation step {step!r} m is not in [0, 10]")
        if beams * columns > MAX_PIXELS:
            raise CodecError(f"image {beams} x {columns} exceeds the limit of {MAX_PIXELS} pixels")
        pos = _FIXED.size
        if len(view) < pos + nlen + _TAIL.size:
            raise CodecError("truncated header")
        try:
            sensor = bytes(view[pos : pos + nlen]).decode("ascii")
        except UnicodeDecodeError as exc:
            raise CodecError("sensor name is not ASCII") from exc
        pos += nlen
        blen, bcrc = _TAIL.unpack_from(view, pos)
        pos += _TAIL.size
        if blen > MAX_BODY or len(view) - pos != blen:
            raise CodecError(f"body length {blen} does not match the {len(view) - pos} bytes that follow the header")
        body = view[pos:]
        crc = zlib.crc32(body) if version == 1 else zlib.crc32(body, zlib.crc32(view[: pos - 4]))
        if crc != bcrc:
            raise CodecError("checksum mismatch (header or body): the bytes are corrupted")
        return cls(codec_id, profile_id, flags, count, step, beams, columns, gcrc, sensor), body


@dataclass
class DecodedFrame:
    points: np.ndarray  # (N, 3) float32, sensor frame
    ring: np.ndarray | None
    column: np.ndarray | None
    intensity: np.ndarray | None
    codec: str
    profile: str
    step: float
    sensor: str
    point_time: np.ndarray | None = None  # (N,) float64 s relative to the frame's stamp; None: all at it

    def __len__(self) -> int:
        return len(self.points)


# ---------------------------------------------------------------------------------------------
# Helpers shared by the codecs.


class Reader:
    """Reads a body front to back; every read past its end is a CodecError, never an IndexError."""

    def __init__(self, view: memoryview):
        self.view = view
        self.pos = 0

    def take(self, n: int) -> memoryview:
        if n < 0 or self.pos + n > len(self.view):
            raise CodecError(f"truncated body: wanted {n} bytes at offset {self.pos} of {len(self.view)}")
        out = self.view[self.pos : self.pos + n]
        self.pos += n
        return out

    def u32(self) -> int:
        return struct.unpack("<I", self.take(4))[0]

    def blob(self) -> memoryview:
        return self.take(self.u32())

    def done(self) -> None:
        if self.pos != len(self.view):
            raise CodecError(f"{len(self.view) - self.pos} unexpected bytes after the body")


def blob(data: bytes) -> bytes:
    return struct.pack("<I", len(data)) + data


_ZC = zstandard.ZstdCompressor(level=3, write_content_size=True)


def zstd(data: bytes) -> bytes:
    return _ZC.compress(data)


def unzstd(data: memoryview | bytes, size: int) -> bytes:
    """Inflate a zstd frame whose decompressed size the format fixes; anything else is a CodecError."""
    data = bytes(data)
    try:
        declared = zstandard.frame_content_size(data)
    except zstandard.ZstdError as exc:
        raise CodecError(f"corrupt zstd block header: {exc}") from exc
    if declared != size:
        raise CodecError(f"zstd block declares {declared} bytes where the format expects {size}")
    try:
        out = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    except zstandard.ZstdError as exc:
        raise CodecError(f"corrupt zstd block: {exc}") from exc
    if len(out) != size:
        raise CodecError(f"zstd block inflated to {len(out)} bytes, expected {size}")
    return out


def geometry_checksum(spec: LidarSpec) -> int:
    """crc32 of what rebuilding points needs: beam elevations (float64) and column count."""
    geo = np.ascontiguousarray(spec.beam_elevations(), dtype="<f8").tobytes() + struct.pack("<I", spec.horizontal_samples)
    return zlib.crc32(geo)


def sensor_of(header: Header) -> LidarSpec:
    """The LidarSpec a header names, checked against its geometry checksum."""
    try:
        spec = preset(header.sensor)
    except InputError as exc:
        raise CodecError(f"unknown sensor {header.sensor!r} in header") from exc
    if (spec.beams, spec.horizontal_samples) != (header.beams, header.columns) or geometry_checksum(spec) != header.geometry_crc:
        raise CodecError(f"sensor {header.sensor!r}: geometry in the header does not match this decoder's preset")
    return spec


def frame_sensor(frame: Frame) -> LidarSpec | None:
    return preset(frame.sensor) if frame.sensor else None


def encode_intensity(intensity: np.ndarray) -> bytes:
    """Intensity is kept exactly (float32 + zstd) when asked for; it is not what the model needs."""
    return zstd(np.ascontiguousarray(intensity, dtype="<f4").tobytes())


def decode_intensity(reader: Reader, count: int) -> np.ndarray:
    return np.frombuffer(unzstd(reader.blob(), 4 * count), dtype="<f4").copy()


# ---------------------------------------------------------------------------------------------
# The generic baseline and the registry.


class ZstdFloat:
    """zstd over float32 xyz (plus uint16 ring/column when organised): exact, ignores the profile."""

    name = "zstd-float"
    codec_id = 0

    def max_error(self, prof: Profile, spec: LidarSpec | None) -> float:
        return 0.0

    def encode(self, frame: Frame, prof: Profile, spec: LidarSpec | None, header: Header) -> tuple[bytes, None]:
        header.step = 0.0
        body = blob(zstd(np.ascontiguousarray(frame.points, dtype="<f4").tobytes()))
        if header.organised:
            rc = np.stack([frame.ring, frame.column]).astype("<u2")
            body += blob(zstd(rc.tobytes()))
        return body, None

    def decode(self, header: Header, reader: Reader, spec: LidarSpec | None) -> DecodedFrame:
        n = header.count
        points = np.frombuffer(unzstd(reader.blob(), 12 * n), dtype="<f4").reshape(n, 3).copy()
        ring = column = None
        if header.organised:
            rc = np.frombuffer(unzstd(reader.blob(), 4 * n), dtype="<u2").reshape(2, n)
            ring, column = rc[0].astype(np.int32), rc[1].astype(np.int32)
            if spec is None:
                raise CodecError("organised frame without a sensor")
            if n and (ring.max() >= spec.beams or column.max() >= spec.horizontal_samples):
                raise CodecError(f"ring/column {ring.max()}/{column.max()} outside the {spec.beams} x {spec.horizontal_samples} image")
        return DecodedFrame(points, ring, column, None, self.name, "", 0.0, header.sensor)


_CODEC_CLASSES = {"zstd-float": "aerotraj.compress.codec:ZstdFloat",
                  "draco": "aerotraj.compress.draco:DracoCodec",
                  "rangeimage": "aerotraj.compress.rangeimage:RangeImageCodec",
                  "rangeimage-zstd": "aerotraj.compress.rangeimage:RangeImageZstd"}
_INSTANCES: dict[str, object] = {}


def codec_names() -> list[str]:
    return list(_CODEC_CLASSES)


def get_codec(name: str):
    if name not in _CODEC_CLASSES:
        raise InputError("codec", name, f"unknown codec; known: {', '.join(_CODEC_CLASSES)}")
    if name not in _INSTANCES:
        module, cls = _CODEC_CLASSES[name].split(":")
        _INSTANCES[name] = getattr(importlib.import_module(module), cls)()
    return _INSTANCES[name]


def _codec_by_id(codec_id: int):
    for name in _CODEC_CLASSES:
        c = get_codec(name)
        if c.codec_id == codec_id:
            return c
    raise CodecError(f"unknown codec id {codec_id}")


def max_error(codec: str, profile_name: str, sensor: str | LidarSpec | None = None) -> float:
    """The guaranteed maximum point error (metres) of `codec` at `profile_name`."""
    spec = preset(sensor) if isinstance(sensor, str) else sensor
    return get_codec(codec).max_error(profile(profile_name), spec)


def _check_frame(frame: Frame, intensity: bool) -> None:
    n = len(frame.points)
    if n > MAX_POINTS:
        raise InputError("points", n, f"at most {MAX_POINTS} points per frame")
    if not np.isfinite(frame.points).all():
        raise InputError("points", "non-finite", "points must be finite")
    for name in ("ring", "column") + (("intensity",) if intensity else ()):
        arr = getattr(frame, name)
        if arr is not None and len(arr) != n:
            raise InputError(name, len(arr), f"must have one entry per point ({n})")
    if intensity and frame.intensity is None:
        raise InputError("intensity", None, "intensity asked for but the frame has none")


def encode(frame: Frame, profile_name: str = "medium", codec: str = "rangeimage", intensity: bool = False) -> bytes:
    """Compress one frame (its points in the sensor frame, their times when it has them) to bytes
    that `decode` reads back."""
    from aerotraj.compress.times import encode_times, nanoseconds

    prof = profile(profile_name)
    impl = get_codec(codec)
    _check_frame(frame, intensity)
    ns = None if frame.point_time is None else nanoseconds(frame.point_time, len(frame.points))
    if intensity and not getattr(impl, "carries_intensity", True):
        raise InputError("intensity", True, f"{codec} reorders points and cannot keep intensity; use rangeimage or zstd-float")
    spec = frame_sensor(frame)
    organised = frame.ring is not None and frame.column is not None and spec is not None
    flags = (FLAG_INTENSITY if intensity else 0) | (FLAG_ORGANISED if organised else 0) | (FLAG_TIME if ns is not None else 0)
    header = Header(impl.codec_id, prof.profile_id, flags, len(frame.points), 0.0)
    if spec is not None:
        header.sensor, header.beams, header.columns = spec.name, spec.beams, spec.horizontal_samples
        header.geometry_crc = geometry_checksum(spec)
        if organised:
            ring, col = np.asarray(frame.ring), np.asarray(frame.column)
            if len(ring) and (ring.min() < 0 or ring.max() >= spec.beams or col.min() < 0 or col.max() >= spec.horizontal_samples):
                raise InputError("ring/column", f"{ring.max()}/{col.max()}", f"must index a {spec.beams} x {spec.horizontal_samples} image")
    # A codec may reorder points (rangeimage emits them in image order); `order` says how (None: not).
    body, order = impl.encode(frame, prof, spec, header)

    def in_order(a):
        return a if order is None else np.asarray(a)[order]

    if intensity:
        body += blob(encode_intensity(in_order(frame.intensity)))
    if ns is not None:  # per-column times need the columns back: not from a codec that drops them
        columns = organised and getattr(impl, "carries_columns", True)
        body += encode_times(in_order(ns), in_order(frame.column) if columns else None, header.columns)
    return header.pack(body)


def decode(data: bytes) -> DecodedFrame:
    """Rebuild a frame from `encode`'s bytes; raises CodecError on anything that is not one."""
    from aerotraj.compress.times import decode_times

    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise CodecError(f"expected bytes, got {type(data).__name__}")
    header, body = Header.unpack(data)
    impl = _codec_by_id(header.codec_id)
    names = {p.profile_id: p.name for p in PROFILES.values()}
    if header.profile_id not in names:
        raise CodecError(f"unknown profile id {header.profile_id}")
    spec = sensor_of(header) if header.sensor else None
    if header.organised and spec is None:
        raise CodecError("organised frame without a sensor")
    reader = Reader(body)
    out = impl.decode(header, reader, spec)
    if header.has_intensity:
        out.intensity = decode_intensity(reader, header.count)
    if header.has_time:
        out.point_time = decode_times(reader, header.count, out.column, header.columns)
    reader.done()
    if len(out.points) != header.count:
        raise CodecError(f"decoded {len(out.points)} points, header says {header.count}")
    if not np.isfinite(out.points).all():
        raise CodecError("decoded points are not all finite")
    out.profile = names[header.profile_id]
    return out
