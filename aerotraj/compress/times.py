"""The time channel of a compressed frame: each point's time (`Frame.point_time`), to 1 ns.

Times are quantised to whole nanoseconds relative to the frame's stamp `Frame.t` (as drivers
publish them: Ouster's column timestamps, Velodyne's and Livox's per-point offsets), so a frame
whose times are whole nanoseconds (`ns / 1e9`, as the simulator and the ingest layer give them)
round-trips bit for bit. Every time must be finite and within ±`MAX_OFFSET_S` of the stamp, three
sweeps of a 10 Hz LiDAR: a time beyond it is a broken clock or a corrupt payload (InputError when
encoding, CodecError when decoding).

Two layouts, chosen by the encoder:
* ``per column``: when the frame is organised and every point of a column shares one time (a
  spinning LiDAR fires all beams of a column at once), one time per column that holds a point,
  in column order; the decoder knows those columns from the decoded points;
* ``per point``: otherwise, one time per point, in the codec's point order.

Either list is coded as int32 second differences (each time predicted from the two before it:
exact for columns firing at a constant rate, which leaves 0 / ±1 ns of rounding) under zstd.
"""

from __future__ import annotations

import numpy as np

from aerotraj.compress.codec import CodecError, Reader, blob, unzstd, zstd
from aerotraj.errors import InputError

MAX_OFFSET_S = 0.3
MAX_OFFSET_NS = round(MAX_OFFSET_S * 1e9)  # second differences stay within ±4 * this < 2^31
PER_POINT, PER_COLUMN = 0, 1


def nanoseconds(point_time: np.ndarray, count: int) -> np.ndarray:
    """`point_time` (s relative to the stamp) as int64 whole nanoseconds; InputError naming the
    field when it does not fit the channel."""
    t = np.asarray(point_time, dtype=np.float64).reshape(-1)
    if len(t) != count:
        raise InputError("point_time", len(t), f"must have one entry per point ({count})")
    if not np.isfinite(t).all():
        raise InputError("point_time", "non-finite", "point times must be finite")
    if len(t) and np.abs(t).max() > MAX_OFFSET_S:
        raise InputError("point_time", f"{np.abs(t).max():g} s", f"must be within ±{MAX_OFFSET_S} s of the frame's stamp")
    return np.rint(t * 1e9).astype(np.int64)


def _pack(ns: np.ndarray) -> bytes:
    d = np.diff(np.diff(ns, prepend=0), prepend=0)
    return blob(zstd(np.ascontiguousarray(d, dtype="<i4").tobytes()))


def _unpack(reader: Reader, count: int) -> np.ndarray:
    d = np.frombuffer(unzstd(reader.blob(), 4 * count), dtype="<i4").astype(np.int64)
    ns = np.cumsum(np.cumsum(d))
    if len(ns) and np.abs(ns).max() > MAX_OFFSET_NS:
        raise CodecError(f"decoded point time {np.abs(ns).max() / 1e9:g} s is beyond ±{MAX_OFFSET_S} s of the stamp")
    return ns


def encode_times(ns: np.ndarray, column: np.ndarray | None, columns: int) -> bytes:
    """The channel for times `ns` (int64 ns, in the codec's point order) and the points' columns
    in the same order (None when the frame is not organised), of an image `columns` wide."""
    if column is not None and len(ns):
        column = np.asarray(column, np.intp)  # fancy indexing by other integer types is 5x slower
        table = np.zeros(columns, np.int64)
        table[column] = ns
        if np.array_equal(table[column], ns):  # every point of a column at its column's time
            present = np.zeros(columns, bool)
            present[column] = True
            return bytes([PER_COLUMN]) + _pack(table[present])
    return bytes([PER_POINT]) + _pack(ns)


def decode_times(reader: Reader, count: int, column: np.ndarray | None, columns: int) -> np.ndarray:
    """Inverse of `encode_times`, given the decoded points' (bound-checked) columns: float64 s."""
    mode = reader.take(1)[0]
    if mode == PER_POINT:
        ns = _unpack(reader, count)
    elif mode == PER_COLUMN:
        if column is None:
            raise CodecError("per-column point times in a frame without columns")
        column = np.asarray(column, np.intp)
        present = np.zeros(columns, bool)
        present[column] = True
        table = np.zeros(columns, np.int64)
        table[present] = _unpack(reader, int(present.sum()))
        ns = table[column]
    else:
        raise CodecError(f"unknown point-time layout {mode}")
    return ns / 1e9
