"""Google Draco (through DracoPy) as the generic point-cloud codec, for comparison.

Draco quantises x, y, z on a grid over the frame's bounding cube with `quantization_bits` per axis.
The profile fixes the grid step (not the bits), so the error does not depend on the frame's extent:
step = range_step / sqrt(3), which gives the same RMS point error as `rangeimage` at the same
profile (uniform error per axis: RMS = step * sqrt(3/12) = range_step / sqrt(12)); the bits are
the fewest that span the frame at that step, and the cube is sized to make the step exact. The
maximum error is half the grid diagonal, step * sqrt(3) / 2. "lossless" here is only near-lossless
(grid step 0.58 mm); Draco cannot be bit-exact on float input. Draco's kd-tree coder reorders the
points, so the decoded frame is unorganised (no ring / column) and its error is measured point to
nearest point (MPEG's D1). A frame with point times is coded with `preserve_order` (Draco's
sequential coder), so that the frame's time channel (aerotraj.compress.times, in the frame's own
point order) stays with its points: a Draco attribute would have to be uint32 nanoseconds, which
Draco's kd-tree codes as a fourth coordinate, and that more than doubled the payload.

Draco's decoder allocates what the bitstream declares before it reads the body, so a payload from
a bad client saying 2^31 points would take the server's memory. `_check_bitstream` therefore
accepts only the layout this encoder writes (a kd-tree point cloud, or a sequential one when the
frame carries times, with one float32 xyz attribute, no metadata) and the point count the frame
header fixed, before DracoPy sees the bytes.
"""

from __future__ import annotations

import math
import struct

import numpy as np

from aerotraj.compress.codec import CodecError, DecodedFrame, Header, Profile, Reader, blob
from aerotraj.errors import InputError
from aerotraj.frame import Frame
from aerotraj.lidar import LidarSpec

MAX_BITS = 30
# Draco bitstream 2.x: "DRACO", major, minor, encoder type (0 = point cloud), method (0 = sequential, 1 = kd-tree),
# flags (uint16, 0 = no metadata), int32 point count, then the attribute layout our encoder writes:
# one attributes decoder holding one attribute, POSITION (0), DT_FLOAT32 (9), 3 components.
_DRACO_HEAD = struct.Struct("<5sBBBBHi")
_DRACO_LAYOUT = bytes([1, 1, 0, 9, 3])


SEQUENTIAL, KD_TREE = 0, 1


def _check_bitstream(data: bytes, count: int, ordered: bool) -> None:
    if len(data) < _DRACO_HEAD.size + len(_DRACO_LAYOUT):
        raise CodecError(f"Draco payload of {len(data)} bytes is shorter than its header")
    magic, major, _minor, kind, method, flags, n = _DRACO_HEAD.unpack_from(data)
    want, what = (SEQUENTIAL, "sequential") if ordered else (KD_TREE, "kd-tree")
    if magic != b"DRACO" or major != 2 or kind != 0 or method != want or flags != 0:
        raise CodecError(f"Draco header {data[:_DRACO_HEAD.size - 4]!r} is not a {what} point cloud "
                         "without metadata (bitstream 2.x), which is what this codec writes here")
    if n != count:
        raise CodecError(f"Draco payload declares {n} points, header says {count}")
    if data[_DRACO_HEAD.size:_DRACO_HEAD.size + len(_DRACO_LAYOUT)] != _DRACO_LAYOUT:
        raise CodecError("Draco attribute layout is not one float32 xyz position attribute")


class DracoCodec:
    name = "draco"
    codec_id = 1
    carries_intensity = False
    carries_columns = False

    @staticmethod
    def grid_step(prof: Profile, spec: LidarSpec | None) -> float:
        return prof.step(spec) / math.sqrt(3)

    def max_error(self, prof: Profile, spec: LidarSpec | None) -> float:
        # Draco computes in float32; allow its rounding on top of half the grid diagonal.
        return self.grid_step(prof, spec) * math.sqrt(3) / 2 * (1 + 1e-4) + 2e-5

    def encode(self, frame: Frame, prof: Profile, spec: LidarSpec | None, header: Header) -> tuple[bytes, None]:
        import DracoPy

        step = self.grid_step(prof, spec)
        pts = np.ascontiguousarray(frame.points, dtype=np.float32)
        lo = pts.min(axis=0) if len(pts) else np.zeros(3, np.float32)
        extent = float((pts.max(axis=0) - lo).max()) if len(pts) else 0.0
        bits = max(1, math.ceil(math.log2(extent / step + 1)))
        if bits > MAX_BITS:
            raise InputError("step", step, f"a {extent:.1f} m frame needs {bits} > {MAX_BITS} Draco bits")
        header.step = step
        body = struct.pack("<B", bits)
        if len(pts):
            data = DracoPy.encode(pts, quantization_bits=bits, compression_level=7,
                                  quantization_range=step * ((1 << bits) - 1), quantization_origin=lo.tolist(),
                                  preserve_order=header.has_time)
            body += blob(data)
        return body, None

    def decode(self, header: Header, reader: Reader, spec: LidarSpec | None) -> DecodedFrame:
        import DracoPy

        n = header.count
        reader.take(1)
        pts = np.zeros((0, 3), np.float32)
        if n:
            data = bytes(reader.blob())
            _check_bitstream(data, n, header.has_time)
            try:
                cloud = DracoPy.decode(data)
            except Exception as exc:  # DracoPy raises its own types, and ValueError for bad buffers
                raise CodecError(f"corrupt Draco payload: {exc}") from exc
            pts = np.asarray(cloud.points, dtype=np.float32).reshape(-1, 3)
            if len(pts) != n:
                raise CodecError(f"Draco payload holds {len(pts)} points, header says {n}")
        return DecodedFrame(pts, None, None, None, self.name, "", header.step, header.sensor)
