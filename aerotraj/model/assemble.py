"""Assembling the 3D model from posed frames, incrementally, as SLAM delivers them.

Each frame's points (sensor frame) go to the world through its 4x4 world <- sensor pose and are
kept per SLAM session. Thinning keeps the model small without going below the target density: a
voxel grid of edge `voxel_size` keeps at most k = ceil(sqrt(2) * density * voxel_size²) points per
voxel (first come, first kept). A plane cuts a cube in at most sqrt(2) * edge² of area, so any
voxel that a surface crosses keeps at least `density` points per m² of that surface, or all the
points it had. Only voxels over the cap lose points; sparse regions are never thinned.

Non-finite points (NaN / inf in the sensor frame or after the pose) are skipped and counted; a frame
with a non-finite or non-rigid pose is skipped whole. Per-voxel counts live in blocks of 4³ voxels
behind an open-addressing hash table (`_VoxelCounts`), filled point by point in arrival order by a
small numba kernel: about twice as fast as probing a NumPy hash table with all of a frame's keys
at once, and faster than a dict per voxel, Open3D's HashMap or larger blocks (docs/measurements.md,
"Model assembly"). Written here because no library offers an incremental
capped voxel filter (Open3D's voxel_down_sample keeps one averaged point per voxel and is not
incremental).
"""

from __future__ import annotations

import copy
import math
import threading
from dataclasses import dataclass, field

import numba
import numpy as np

from aerotraj.errors import require
from aerotraj.model.spill import Spill, rigid

_REACH = 1 << 20  # voxel coordinates must be within ±2^20 (±52 km at 0.05 m voxels)
_OFF = 1 << 20  # block coordinates (voxel >> 2) + _OFF are in [0, 2^21): 21 bits per axis, keys >= 0
_EMPTY = -1
_CHUNK = 1 << 17  # points per kernel call (a frame is one call)
_MUL = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing: the top bits of key * 2^64/phi


@dataclass
class PointModel:
    """The model: ENU metres plus per-point attributes."""

    xyz: np.ndarray  # (N, 3) float64, world ENU
    gps_time: np.ndarray  # (N,) float64 s, the time of the frame the point came from
    session: np.ndarray  # (N,) uint16 SLAM session id
    intensity: np.ndarray | None = None  # (N,) float32, 0 for frames that had none

    def __len__(self) -> int:
        return len(self.xyz)


@dataclass
class AssemblyStats:
    frames: int = 0
    frames_empty: int = 0
    frames_bad_pose: int = 0
    points_in: int = 0
    points_nonfinite: int = 0
    points_outside: int = 0  # beyond the region kept (ModelAssembler's `region`)
    points_thinned: int = 0
    points_kept: int = 0


@dataclass
class _Session:
    xyz: list = field(default_factory=list)
    t: list = field(default_factory=list)
    intensity: list = field(default_factory=list)
    across: list = field(default_factory=list)  # per chunk: its points that fit under the cap across sessions too
    voxels: _VoxelCounts | None = None


def _shift(keys: np.ndarray) -> int:
    return 64 - (len(keys).bit_length() - 1)


@numba.njit(cache=True, nogil=True)
def _slot(table: np.ndarray, key: int, shift: int) -> int:
    """The slot holding `key`, or the empty slot where it goes (linear probing; 2^(64 - shift) slots)."""
    mask = len(table) - 1
    h = np.int64((np.uint64(key) * _MUL) >> np.uint64(shift))
    while table[h, 0] != key and table[h, 0] != _EMPTY:
        h = (h + 1) & mask
    return h


@numba.njit(cache=True, nogil=True)
def _admit(xyz, voxel, cap, table, shift, pool, blocks, keep):
    """Per point in order: find (or open) its block, keep it if its voxel (floor(xyz / voxel), as
    NumPy computes it) has room. Returns the block count and how many voxels got their first point."""
    new, last, b = 0, np.int64(_EMPTY), 0
    for i in range(len(xyz)):
        x, y, z = np.int64(math.floor(xyz[i, 0] / voxel)), np.int64(math.floor(xyz[i, 1] / voxel)), np.int64(math.floor(xyz[i, 2] / voxel))
        key = (((x >> 2) + _OFF) << 42) | (((y >> 2) + _OFF) << 21) | ((z >> 2) + _OFF)
        if key != last:  # a return often falls into the block of the one before: no probe then
            h = _slot(table, key, shift)
            if table[h, 0] == _EMPTY:
                table[h, 0], table[h, 1] = key, blocks
                blocks += 1
            b, last = table[h, 1], key
        v = ((x & 3) << 4) | ((y & 3) << 2) | (z & 3)
        c = pool[b, v]
        keep[i] = c < cap
        if c < cap:
            new += c == 0
            pool[b, v] = c + 1
    return blocks, new


@numba.njit(cache=True, nogil=True)
def _rehash(old, table, shift):
    for h in range(len(old)):
        if old[h, 0] != _EMPTY:
            g = _slot(table, old[h, 0], shift)
            table[g, 0], table[g, 1] = old[h, 0], old[h, 1]


class _VoxelCounts:
    """Points kept per voxel, in 4³-voxel blocks: an open-addressing hash table (block key ->
    block index; linear probing, Fibonacci hashing) over a pool of 64 uint8 counts per block (one
    cache line). 30 % of a frame's consecutive returns fall into the block before them, which
    saves their probe, and a block's counts share a cache line; the table holds 8x fewer keys than
    one per voxel would (it never rehashes a voxel). The points are taken one by one in arrival
    order: exactly first come, first kept."""

    def __init__(self, cap: int):
        self.cap = cap
        self.used = 0  # voxels holding >= 1 point
        self.blocks = 0
        self.table = np.full((1 << 12, 2), _EMPTY, dtype=np.int64)  # per slot: block key, block index
        self.pool = np.zeros((1 << 11, 64), dtype=np.uint8)

    def _reserve(self, extra: int) -> None:
        """Room for `extra` new blocks: table load under 1/2 (short probe runs) and pool rows."""
        if 2 * (self.blocks + extra) > len(self.table):
            size = len(self.table)
            while 2 * (self.blocks + extra) > size:
                size *= 2
            table = np.full((size, 2), _EMPTY, dtype=np.int64)
            _rehash(self.table, table, _shift(table))
            self.table = table
        if self.blocks + extra > len(self.pool):
            pool = np.zeros((max(2 * len(self.pool), self.blocks + extra), 64), dtype=np.uint8)
            pool[: self.blocks] = self.pool[: self.blocks]
            self.pool = pool

    def admit(self, xyz: np.ndarray, voxel: float) -> np.ndarray:
        """Mask of the points ((N, 3) in arrival order, |xyz / voxel| < 2^20) that still fit under
        the cap of their voxel of edge `voxel`; counts them."""
        xyz = np.ascontiguousarray(xyz, dtype=np.float64).reshape(-1, 3)
        keep = np.empty(len(xyz), dtype=bool)
        # In chunks: room is reserved as if every point opened a block, which for a whole model
        # at once (`model()` across sessions) would be gigabytes.
        for a in range(0, len(xyz), _CHUNK):
            chunk = xyz[a : a + _CHUNK]
            self._reserve(len(chunk))
            self.blocks, new = _admit(chunk, float(voxel), self.cap, self.table, _shift(self.table), self.pool, self.blocks, keep[a : a + _CHUNK])
            self.used += new
        return keep


def first_come(xyz: np.ndarray, voxel: float, cap: int = 1) -> np.ndarray:
    """Keep-mask of the first `cap` points, in order, of each voxel of edge `voxel`."""
    return _VoxelCounts(cap).admit(xyz, voxel)


def _transform(pts: np.ndarray, T: np.ndarray) -> np.ndarray:
    """pts @ R.T + t, the translation added in place (a third of the time of a new array)."""
    world = pts @ T[:3, :3].T
    world += T[:3, 3]
    return world


class ModelAssembler:
    """Add posed frames as they arrive; `model()` gives the merged, thinned model.

    target_density None keeps every finite point (voxel_size is then unused). With `spill` (a file
    path) the poses may still move (a refinement, a smoothed pose graph): each frame's kept points
    stay in that file in the sensor frame, `repose` gives the frames new poses and `settle` places
    them once the poses are final. The thinning chose the points under the poses the frames came
    with: the end moves each frame rigidly by centimetres to decimetres, so what a frame kept still
    covers its surfaces at the target density, and which points are kept depends on the frames as
    they arrived, never on when the end's poses came. Without a spill the kept points are held in
    the world frame in memory. `region` ((x, y) lowest and highest corner, world metres): points
    whose pose puts them outside it stay out, as they come (the end's moves of centimetres to
    decimetres do not bring them back). Calls may come from two threads (the frame loop assembles
    beside its frame path): a lock serialises them.
    """

    def __init__(self, target_density: float | None = None, voxel_size: float = 0.05, spill=None, region=None):
        require(voxel_size > 0 and math.isfinite(voxel_size), "voxel_size", voxel_size, "must be a positive number of metres")
        require(target_density is None or (target_density > 0 and math.isfinite(target_density)), "target_density", target_density, "must be positive points/m² or None")
        self.voxel_size = float(voxel_size)
        self.target_density = target_density
        self.cap = None if target_density is None else max(1, math.ceil(math.sqrt(2) * target_density * voxel_size**2))
        require(self.cap is None or self.cap <= 255, "target_density", target_density, f"over 255 points per {voxel_size} m voxel; use smaller voxels")
        self.stats = AssemblyStats()
        self._sessions: dict[int, _Session] = {}
        self._any_intensity = False
        self._spill = None if spill is None else Spill(spill)
        self.region = None if region is None else tuple(np.asarray(c, np.float64).reshape(2) for c in region)
        require(self.region is None or bool(np.all(self.region[0] <= self.region[1])), "region", region, "lowest corner must not exceed the highest")
        self._across: _VoxelCounts | None = None  # every session's kept points, sessions in order: the cap across sessions
        self._lock = threading.Lock()

    @property
    def spilled(self) -> bool:
        """Frames wait in the spill file for their final poses (`settle` not yet called)."""
        return self._spill is not None

    def add(self, points, pose, session: int = 0, t: float = 0.0, intensity=None, key: int = 0) -> int:
        """Add one frame: points (N, 3) in the sensor frame, pose 4x4 world <- sensor; `key` names
        it for `repose` (spill only). Returns points kept. Sessions come in order (a frame of an
        earlier session than one already added is refused): the cap across sessions is counted as
        the frames come, earlier sessions first."""
        require(0 <= int(session) < 65536, "session", session, "must be in [0, 65535]")
        last = max(self._sessions, default=0)
        require(int(session) >= last, "session", session, f"sessions come in order: session {last} has frames already")
        with self._lock:
            return self._add(points, pose, int(session), float(t), intensity, int(key))

    def _add(self, points, pose, session: int, t: float, intensity, key: int) -> int:
        self.stats.frames += 1
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        T = np.asarray(pose, dtype=np.float64)
        if len(pts) == 0:
            self.stats.frames_empty += 1
            return 0
        if not rigid(T):
            self.stats.frames_bad_pose += 1
            self.stats.points_in += len(pts)
            return 0
        self.stats.points_in += len(pts)
        reach = (_REACH - 1) * self.voxel_size  # the voxel coordinate range
        # Fast path, whole-array reductions only: a NaN / inf anywhere makes the sum non-finite.
        world = _transform(pts, T) if np.isfinite(pts.sum()) else None
        if world is not None and np.abs(world).max() < reach:
            ok = None
        else:
            ok = np.isfinite(pts).all(axis=1)
            world = _transform(np.where(ok[:, None], pts, 0.0), T)
            ok &= (np.abs(world) < reach).all(axis=1)
            self.stats.points_nonfinite += len(ok) - int(np.count_nonzero(ok))
        if self.region is not None:
            (x0, y0), (x1, y1) = self.region
            x, y = world[:, 0], world[:, 1]
            inside = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
            before = len(world) if ok is None else int(np.count_nonzero(ok))
            ok = inside if ok is None else ok & inside
            self.stats.points_outside += before - int(np.count_nonzero(ok))
        inten = None if intensity is None else np.asarray(intensity, dtype=np.float32).reshape(-1)
        if inten is not None:
            require(len(inten) == len(pts), "intensity", inten.shape, f"need one value per point ({len(pts)})")
            if not np.isfinite(inten.sum()):
                ok = np.isfinite(inten) if ok is None else ok & np.isfinite(inten)
            self._any_intensity = True
        spill = self._spill is not None
        if ok is not None:  # np.compress: several times faster than a boolean index on (N, 3)
            world = np.compress(ok, world, axis=0)
            inten = None if inten is None else inten[ok]
            pts = np.compress(ok, pts, axis=0) if spill else pts
        s = self._sessions.setdefault(session, _Session())
        if self.cap is not None and len(world):
            keep = self._thin(world, s)
            self.stats.points_thinned += len(keep) - int(np.count_nonzero(keep))
            world = np.compress(keep, world, axis=0)
            inten = None if inten is None else inten[keep]
            pts = np.compress(keep, pts, axis=0) if spill else pts
        if len(world):
            inten = inten if inten is not None else np.zeros(len(world), np.float32)
            across = self._thin_across(world, session)
            if spill:
                self._spill.add(key, session, t, T, pts, inten, across)
            else:
                s.xyz.append(world)
                s.t.append(np.full(len(world), t))
                s.intensity.append(inten)
                s.across.append(across)
        self.stats.points_kept += len(world)
        return len(world)

    def add_frame(self, frame, pose, session: int = 0) -> int:
        """Add an aerotraj Frame under `pose` (world <- sensor)."""
        return self.add(frame.points, pose, session, frame.t, frame.intensity)

    def _thin(self, world: np.ndarray, s: _Session) -> np.ndarray:
        """Keep-mask of `world` under the cap, counted into session `s`."""
        if s.voxels is None:
            s.voxels = _VoxelCounts(self.cap)
        return s.voxels.admit(world, self.voxel_size)

    def _thin_across(self, world: np.ndarray, session: int) -> np.ndarray:
        """Keep-mask of session `session`'s kept points `world` under the cap across sessions. The
        first session's own counts are those until a later session comes: then they are copied."""
        first = min(self._sessions)
        if self.cap is None or session == first:
            return np.ones(len(world), bool)
        if self._across is None:
            self._across = copy.deepcopy(self._sessions[first].voxels) or _VoxelCounts(self.cap)
        return self._across.admit(world, self.voxel_size)

    def drop_session_after(self, session: int, t: float) -> int:
        """Remove a session's points from frames later than t (e.g. after its last good segment)."""
        with self._lock:
            s = self._sessions.get(int(session))
            if s is None:
                return 0
            if self._spill is not None:
                dropped = self._spill.drop_after(int(session), t)
                xyz = self._spill.place(self._spill.of(int(session)))[0]
            else:
                if not s.xyz:
                    return 0
                xyz, ts, it = np.concatenate(s.xyz), np.concatenate(s.t), np.concatenate(s.intensity)
                keep = ts <= t
                xyz, s.xyz, s.t, s.intensity = xyz[keep], [xyz[keep]], [ts[keep]], [it[keep]]
                dropped = int((~keep).sum())
            s.voxels = None
            if self.cap is not None and len(xyz):
                self._thin(xyz, s)  # rebuild the counts; all fit (they were kept before)
            self._recount_across()
            self.stats.points_kept -= dropped
            return dropped

    def _recount_across(self) -> None:
        """The cap across sessions counted again over what is left, sessions in order."""
        self._across = None
        for sid in self.sessions:
            s = self._sessions[sid]
            if self._spill is not None:
                frames = self._spill.of(sid)
                if len(frames):
                    self._spill.set_across(frames, self._thin_across(self._spill.place(frames)[0], sid))
            elif s.xyz:
                s.xyz, s.t, s.intensity = [np.concatenate(s.xyz)], [np.concatenate(s.t)], [np.concatenate(s.intensity)]
                s.across = [self._thin_across(s.xyz[0], sid)]

    def repose(self, poses) -> None:
        """Spilled frames to new poses: `poses[key]` (4x4 world <- sensor) for the frame added with
        `key`; a frame whose new pose is not rigid and finite is left out (`frames_bad_pose`)."""
        require(self._spill is not None, "repose", "no spill", "only frames kept in a spill file can move")
        with self._lock:
            self.stats.frames_bad_pose += (bad := self._spill.repose(poses))[0]
            self.stats.points_kept -= bad[1]

    def settle(self) -> None:
        """The poses are final: the spilled frames placed at them, held in memory from now on (as
        without a spill), and the spill file removed."""
        with self._lock:
            if self._spill is None:
                return
            for sid, s in self._sessions.items():
                frames = self._spill.of(sid)
                xyz, t, inten, _ = self._spill.place(frames)
                s.xyz, s.t, s.intensity = ([xyz], [t], [inten]) if len(xyz) else ([], [], [])
                s.across = [self._spill.across_of(frames)] if len(xyz) else []
            self._spill.close()
            self._spill = None

    @property
    def sessions(self) -> list[int]:
        return sorted(self._sessions)

    def model(self, sessions=None, thin_across_sessions: bool = True) -> PointModel:
        """The merged model (earlier sessions first); the per-voxel cap is applied across sessions
        too, as it was counted when the frames came (every session, in order). Spilled frames are
        placed at their current poses."""
        with self._lock:
            ids = [i for i in (self.sessions if sessions is None else sessions) if i in self._sessions]
            if self._spill is not None:
                frames = self._spill.of(*ids)
                ids = sorted({self._spill.session[f] for f in frames})
                xyz, t, inten, sid = self._spill.place(frames)
                parts = [([xyz], [t], [inten], [sid], [self._spill.across_of(frames)])]
            else:
                ids = [i for i in ids if self._sessions[i].xyz]
                # the lists as they are now (the frame thread may add to them once the lock is let go)
                parts = [(list(s.xyz), list(s.t), list(s.intensity), [np.full(len(a), i, np.uint16) for a in s.xyz], list(s.across))
                         for i, s in ((i, self._sessions[i]) for i in ids)]
        thin = self.cap is not None and len(ids) > 1 and thin_across_sessions
        keep = [k if thin else None for p in parts for k in p[4]]
        xyz, t, inten, sid = (_gather([a for p in parts for a in p[f]], keep, empty, dtype)
                              for f, empty, dtype in ((0, (0, 3), np.float64), (1, (0,), np.float64), (2, (0,), np.float32), (3, (0,), np.uint16)))
        return PointModel(xyz, t, sid, inten if self._any_intensity else None)


def _gather(arrays: list, keep: list, empty: tuple, dtype) -> np.ndarray:
    """The arrays end to end, each cut to its keep-mask (None: all of it), in one copy (one array
    kept whole is itself, no copy); an empty one for none."""
    if not arrays:
        return np.zeros(empty, dtype)
    if len(arrays) == 1 and keep[0] is None:
        return arrays[0]
    sizes = [len(a) if k is None else int(np.count_nonzero(k)) for a, k in zip(arrays, keep)]
    out = np.empty((sum(sizes), *arrays[0].shape[1:]), arrays[0].dtype)
    o = 0
    for a, k, n in zip(arrays, keep, sizes):
        if k is None:
            out[o : o + n] = a
        else:
            np.compress(k, a, axis=0, out=out[o : o + n])  # several times faster than a boolean index on (N, 3)
        o += n
    return out
