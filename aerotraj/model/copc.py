"""COPC files (Cloud Optimized Point Cloud, copc.io, version 1.0): a LAZ 1.4 file whose points
lie in the chunks of an octree's nodes, so that QGIS, Potree, CesiumJS (through its COPC
loaders) and laspy's CopcReader read the part and the level of detail they show, not the whole.

laspy and lazrs read COPC but do not write it; copclib's Python binding cannot describe extra
dimensions (session_id) or add VLRs (the CRS and aerotraj's ENU origin) and PDAL's needs the PDAL
C++ library. So it is written here, following the spec, from the same laspy records as model.laz
(`aerotraj.model.io.las_data`): the octree is a cube around the points; each node keeps one point
per cell of a 128^3 grid over it (the first of a fixed shuffled order: evenly spread, the same file
each time) and hands the rest down to its eight children; a node with LEAF_POINTS or fewer keeps
them all. The file is the header, the COPC info VLR first (as the spec requires), the other VLRs,
one variable-size LAZ chunk per node (lazrs), the chunk table, and the hierarchy as one EVLR page.
"""

from __future__ import annotations

import copy
import struct
from pathlib import Path

import numpy as np

from aerotraj.errors import require
from aerotraj.atomic_file import write_atomically

GRID_BITS = 7  # a node's subsample grid has 2**GRID_BITS cells per axis: the root's spacing is its width / 128
LEAF_POINTS = 100_000  # a node with at most this many points left keeps them all
MAX_DEPTH = 14  # with GRID_BITS, 21 bits per axis: a point's Morton code fits 63 bits
_BITS = GRID_BITS + MAX_DEPTH
_INFO_SIZE = 160  # bytes of the copc info record


def _spread(v: np.ndarray) -> np.ndarray:
    """21-bit integers with two zero bits after each bit (one axis of a Morton code)."""
    v = v.astype(np.uint64)
    for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
        v = (v | (v << np.uint64(shift))) & np.uint64(mask)
    return v


def _runs(sorted_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(start, length) of each run of equal values."""
    starts = np.flatnonzero(np.r_[True, sorted_ids[1:] != sorted_ids[:-1]])
    return starts, np.diff(np.r_[starts, len(sorted_ids)])


def octree_keys(xyz: np.ndarray, lo: np.ndarray, size: float, seed: int = 0) -> np.ndarray:
    """(N, 4) int32 voxel key (depth, x, y, z) of the node each point goes to, in the cube of edge
    `size` from `lo`. Points sorted by Morton code lie together per node and per grid cell at every
    depth, so each level is runs over one sorted array."""
    q = np.clip(np.floor((xyz - lo) / size * 2**_BITS), 0, 2**_BITS - 1).astype(np.int64)
    code = (_spread(q[:, 0]) << np.uint64(2)) | (_spread(q[:, 1]) << np.uint64(1)) | _spread(q[:, 2])
    order = np.argsort(code, kind="stable")
    code, q = code[order], q[order]
    rank = np.random.default_rng(seed).permutation(len(code))  # a cell keeps its point of lowest rank
    depth = np.full(len(code), MAX_DEPTH, np.int32)
    rest = np.arange(len(code))
    for d in range(MAX_DEPTH):
        c = code[rest]
        starts, counts = _runs(c >> np.uint64(3 * (_BITS - d)))
        take = np.repeat(counts <= LEAF_POINTS, counts)
        starts, counts = _runs(c >> np.uint64(3 * (_BITS - d - GRID_BITS)))
        r = rank[rest]
        take |= r == np.repeat(np.minimum.reduceat(r, starts), counts)
        depth[rest[take]] = d
        rest = rest[~take]
        if not len(rest):
            break
    keys = np.empty((len(code), 4), np.int32)
    keys[order] = np.column_stack([depth, q >> (_BITS - depth)[:, None]])
    return keys


def write_copc(path, las) -> Path:
    """Write a laspy.LasData (LAS 1.4, point format 6-8, with its CRS) as a COPC file."""
    import laspy
    import lazrs

    header = copy.deepcopy(las.header)
    pf = header.point_format
    require(len(las.points) > 0, "las", "0 points", "nothing to write")
    require(str(header.version) == "1.4" and pf.id in (6, 7, 8), "las.header", f"LAS {header.version} format {pf.id}",
            "COPC needs LAS 1.4 with point format 6, 7 or 8")
    require(header.parse_crs() is not None, "las.header", "no CRS", "COPC needs the CRS (WKT)")
    header.update(las.points)
    xyz = np.column_stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z)])
    # The cube: from the header's minimum corner, as wide as the widest extent. Readers place the
    # nodes from the info's centre and half size (laspy) or from the header's corner and extent
    # (copclib); both agree on this cube.
    half = float(max(np.ptp(xyz, axis=0).max(), header.scales.max())) / 2
    lo = np.asarray(header.mins, float)
    keys = octree_keys(xyz, lo, 2 * half)
    order = np.lexsort(keys.T[::-1])  # node by node
    keys, records = keys[order], las.points.array[order]
    starts = np.flatnonzero(np.r_[True, (keys[1:] != keys[:-1]).any(axis=1)])
    counts = np.diff(np.r_[starts, len(keys)])

    vlr = lazrs.LazVlr.new_for_compression(pf.id, pf.num_extra_bytes, True)
    for old in [v for v in header.vlrs if v.user_id == "copc"]:  # a COPC file's own, rewritten
        header.vlrs.remove(old)
    header.vlrs.insert(0, laspy.VLR("copc", 1, "copc info", bytes(_INFO_SIZE)))
    header.vlrs.append(laspy.vlrs.known.LasZipVlr(vlr.record_data()))
    header.set_compressed(True)
    info = dict(center=lo + half, half=half, spacing=2 * half / 2**GRID_BITS, gps=(float(header.min_gps_time), float(header.max_gps_time)))

    def write(tmp):
        with open(tmp, "w+b") as f:
            header.write_to(f)
            comp = lazrs.LasZipCompressor(f, vlr)
            for k, (s, c) in enumerate(zip(starts, counts)):
                if k:
                    comp.finish_current_chunk()  # one chunk per node (after the last, it would add an empty one)
                comp.compress_many(np.frombuffer(records[s:s + c].tobytes(), np.uint8))
            comp.done()
            f.seek(header.offset_to_point_data)
            sizes = np.array([b for _, b in lazrs.read_chunk_table(f, vlr)], np.int64)
            _finish(f, header, keys[starts], counts, sizes, info)

    return write_atomically(path, write)


def _finish(f, header, node_keys: np.ndarray, counts: np.ndarray, sizes: np.ndarray, info: dict) -> None:
    """Append the hierarchy EVLR, then rewrite the header with the EVLR and the copc info."""
    import laspy

    offsets = header.offset_to_point_data + 8 + np.r_[0, np.cumsum(sizes)[:-1]]  # after the chunk table's offset
    entries = np.zeros(len(counts), dtype=[("key", "<i4", 4), ("offset", "<u8"), ("size", "<i4"), ("count", "<i4")])
    entries["key"], entries["offset"], entries["size"], entries["count"] = node_keys, offsets, sizes, counts
    page = entries.tobytes()
    f.seek(0, 2)
    evlr_at = f.tell()
    f.write(struct.pack("<H16sHQ32s", 0, b"copc", 1000, len(page), b"copc hierarchy") + page)
    record = struct.pack("<3d2d2Q2d88x", *info["center"], info["half"], info["spacing"], evlr_at + 60, len(page), *info["gps"])
    header.vlrs[0] = laspy.VLR("copc", 1, "copc info", record)
    header.start_of_first_evlr, header.number_of_evlrs = evlr_at, 1
    f.seek(0)
    header.write_to(f, ensure_same_size=True)


def laz_to_copc(src, dst) -> Path:
    """The LAZ file `src` (as write_laz makes it) again as COPC at `dst`: same points, CRS and VLRs."""
    import laspy

    with laspy.open(src, laz_backend=laspy.LazBackend.Lazrs) as f:
        return write_copc(dst, f.read())
