"""Assembling the 3D model from posed frames, incrementally, as SLAM delivers them.

Each frame's points (sensor frame) go to the world through its 4x4 world <- sensor pose and are
kept per SLAM session. Thinning keeps the model small without going below the target density: a
voxel grid of edge `voxel_size` keeps at most k = ceil(sqrt(2) * density * voxel_size²) points per
voxel (first come, first kept). A plane cuts a cube in at most sqrt(2) * edge² of area, so any
voxel that a surface crosses keeps at least `density` points per m² of that surface, or all the
points it had. Only voxels over the cap lose points; sparse regions are never thinned.

Non-finite points (NaN / inf in the sensor frame or after the pose) are skipped and counted; a frame
with a non-finite or non-rigid pose is skipped whole. Per-voxel counts live in an open-addressing
hash table held in two NumPy arrays (int64 keys, uint8 counts; linear probing of all of a frame's
keys at once), written here because no library offers an incremental capped voxel filter (Open3D's
voxel_down_sample keeps one averaged point per voxel and is not incremental; a Python dict per voxel
and Open3D's core HashMap measured 3-5x slower per frame, dense 16³ count blocks behind a dict of
blocks, thousands of dict look-ups per 40,000-point frame, 2.5-3x slower).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from aerotraj.errors import require

_BLOCK = 4  # keys are block-major over blocks of 16³ voxels (log2 of the block edge)
_BITS = 17  # per axis for the block index: ±2^16 blocks (±52 km at 0.05 m voxels)
_OFF = 1 << (_BITS - 1)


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
    points_thinned: int = 0
    points_kept: int = 0


@dataclass
class _Session:
    xyz: list = field(default_factory=list)
    t: list = field(default_factory=list)
    intensity: list = field(default_factory=list)
    voxels: _VoxelCounts | None = None


def _pack(ijk: np.ndarray) -> np.ndarray:
    """Voxel key, block-major (block index, then the voxel within its block), so sorting keys groups blocks."""
    b = (ijk >> _BLOCK) + _OFF
    m = (1 << _BLOCK) - 1
    block = (b[:, 0] << (2 * _BITS)) | (b[:, 1] << _BITS) | b[:, 2]
    local = (((ijk[:, 0] & m) << _BLOCK | (ijk[:, 1] & m)) << _BLOCK) | (ijk[:, 2] & m)
    return (block << (3 * _BLOCK)) | local


def _cap_ranks(keys: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per point: its arrival rank within its voxel and its voxel's index; per voxel: key, count."""
    order = np.argsort(keys, kind="stable")
    sk = keys[order]
    start = np.flatnonzero(np.concatenate([[True], sk[1:] != sk[:-1]]))  # sorted already: no np.unique
    counts = np.diff(np.append(start, len(sk)))
    rank = np.empty(len(keys), dtype=np.int64)
    rank[order] = np.arange(len(keys)) - np.repeat(start, counts)
    inverse = np.empty(len(keys), dtype=np.int64)
    inverse[order] = np.repeat(np.arange(len(start)), counts)
    return rank, inverse, sk[start], counts


class _VoxelCounts:
    """Points kept per voxel in an open-addressing hash table (voxel key -> uint8 count), probed
    for all of a frame's points at once: Python work per frame is per probe round (a few tens),
    not per voxel or block."""

    _EMPTY = -1  # keys are non-negative (see _pack)
    _MUL = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing: the top bits of key * 2^64/phi

    def __init__(self, cap: int):
        self.cap = cap
        self.used = 0
        self._alloc(1 << 16)

    def _alloc(self, size: int) -> None:
        self.bits = size.bit_length() - 1
        self.keys = np.full(size, self._EMPTY, dtype=np.int64)
        self.counts = np.zeros(size, dtype=np.uint8)

    def _slots(self, keys: np.ndarray) -> np.ndarray:
        """Each key's slot, claiming empty slots for new keys (linear probing, all keys per round).

        Keys that race for one empty slot all write it; one wins and the rest, like any key that
        meets another key, move to the next slot. Slots are never freed, so this is exact."""
        mask = len(self.keys) - 1
        slot = ((keys.view(np.uint64) * self._MUL) >> np.uint64(64 - self.bits)).astype(np.int64)
        h, k, todo = slot, keys, None  # round one works on all keys in place
        while len(h):
            cur = self.keys[h]
            empty = np.flatnonzero(cur == self._EMPTY)
            if len(empty):
                self.keys[h[empty]] = k[empty]
                cur[empty] = self.keys[h[empty]]
            miss = np.flatnonzero(cur != k)
            if todo is not None:
                hit = np.ones(len(h), dtype=bool)
                hit[miss] = False
                slot[todo[hit]] = h[hit]
            todo = miss if todo is None else todo[miss]
            h, k = (h[miss] + 1) & mask, k[miss]
        return slot

    def _reserve(self, extra: int) -> None:
        """Keep the load under 1/2 even if all `extra` keys are new, so probe runs stay short."""
        if 2 * (self.used + extra) <= len(self.keys):
            return
        full = self.keys != self._EMPTY
        old_keys, old_counts = self.keys[full], self.counts[full]
        size = len(self.keys)
        while 2 * (self.used + extra) > size:
            size *= 2
        self._alloc(size)
        self.counts[self._slots(old_keys)] = old_counts

    def admit(self, keys: np.ndarray) -> np.ndarray:
        """Mask of the points (by key, in arrival order) that still fit under the cap; counts them."""
        self._reserve(len(keys))
        slot = self._slots(keys)
        # Group by slot in arrival order: slot * n + index is unique, so a plain value sort (4x
        # faster than a stable argsort) does it, while the product fits in int64.
        n = len(keys)
        if n * len(self.keys) < 1 << 62:
            order = np.sort(slot * n + np.arange(n)) % n
        else:
            order = np.argsort(slot, kind="stable")
        ss = slot[order]
        start = np.flatnonzero(np.concatenate([[True], ss[1:] != ss[:-1]]))
        per = np.diff(np.append(start, n))
        voxel = ss[start]
        have = self.counts[voxel].astype(np.int64)
        self.used += int(np.count_nonzero(have == 0))  # every voxel in the table keeps >= 1 point
        room = np.maximum(self.cap - have, 0)
        self.counts[voxel] += np.minimum(per, room).astype(np.uint8)
        keep = np.empty(n, dtype=bool)
        keep[order] = np.arange(n) - np.repeat(start, per) < np.repeat(room, per)
        return keep


class ModelAssembler:
    """Add posed frames as they arrive; `model()` gives the merged, thinned model.

    target_density None keeps every finite point (voxel_size is then unused).
    """

    def __init__(self, target_density: float | None = None, voxel_size: float = 0.05):
        require(voxel_size > 0 and math.isfinite(voxel_size), "voxel_size", voxel_size, "must be a positive number of metres")
        require(target_density is None or (target_density > 0 and math.isfinite(target_density)), "target_density", target_density, "must be positive points/m² or None")
        self.voxel_size = float(voxel_size)
        self.target_density = target_density
        self.cap = None if target_density is None else max(1, math.ceil(math.sqrt(2) * target_density * voxel_size**2))
        require(self.cap is None or self.cap <= 255, "target_density", target_density, f"over 255 points per {voxel_size} m voxel; use smaller voxels")
        self.stats = AssemblyStats()
        self._sessions: dict[int, _Session] = {}
        self._any_intensity = False

    def add(self, points, pose, session: int = 0, t: float = 0.0, intensity=None) -> int:
        """Add one frame: points (N, 3) in the sensor frame, pose 4x4 world <- sensor. Returns points kept."""
        require(0 <= int(session) < 65536, "session", session, "must be in [0, 65535]")
        self.stats.frames += 1
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        T = np.asarray(pose, dtype=np.float64)
        if len(pts) == 0:
            self.stats.frames_empty += 1
            return 0
        if T.shape != (4, 4) or not np.isfinite(T).all() or not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6):
            self.stats.frames_bad_pose += 1
            self.stats.points_in += len(pts)
            return 0
        self.stats.points_in += len(pts)
        reach = ((_OFF - 1) << _BLOCK) * self.voxel_size  # the key range
        # Fast path, whole-array reductions only: a NaN / inf anywhere makes the sum non-finite.
        world = pts @ T[:3, :3].T + T[:3, 3] if np.isfinite(pts.sum()) else None
        if world is not None and np.abs(world).max() < reach:
            ok = None
        else:
            ok = np.isfinite(pts).all(axis=1)
            world = np.where(ok[:, None], pts, 0.0) @ T[:3, :3].T + T[:3, 3]
            ok &= (np.abs(world) < reach).all(axis=1)
            self.stats.points_nonfinite += len(ok) - int(np.count_nonzero(ok))
        inten = None if intensity is None else np.asarray(intensity, dtype=np.float32).reshape(-1)
        if inten is not None:
            require(len(inten) == len(pts), "intensity", inten.shape, f"need one value per point ({len(pts)})")
            if not np.isfinite(inten.sum()):
                ok = np.isfinite(inten) if ok is None else ok & np.isfinite(inten)
            self._any_intensity = True
        if ok is not None:
            world = world[ok]
            inten = None if inten is None else inten[ok]
        s = self._sessions.setdefault(int(session), _Session())
        if self.cap is not None and len(world):
            keep = self._thin(world, s)
            self.stats.points_thinned += len(keep) - int(np.count_nonzero(keep))
            world = world[keep]
            inten = None if inten is None else inten[keep]
        if len(world):
            s.xyz.append(world)
            s.t.append(np.full(len(world), float(t)))
            s.intensity.append(inten if inten is not None else np.zeros(len(world), np.float32))
        self.stats.points_kept += len(world)
        return len(world)

    def add_frame(self, frame, pose=None, session: int = 0) -> int:
        """Add an aerotraj Frame under `pose` (default: its true pose)."""
        T = frame.pose_true if pose is None else pose
        return self.add(frame.points, T if T is not None else np.full((4, 4), np.nan), session, frame.t, frame.intensity)

    def _keys(self, world: np.ndarray) -> np.ndarray:
        return _pack(np.floor(world / self.voxel_size).astype(np.int64))

    def _thin(self, world: np.ndarray, s: _Session) -> np.ndarray:
        if s.voxels is None:
            s.voxels = _VoxelCounts(self.cap)
        return s.voxels.admit(self._keys(world))

    def drop_session_after(self, session: int, t: float) -> int:
        """Remove a session's points from frames later than t (e.g. after its last good segment)."""
        s = self._sessions.get(int(session))
        if s is None or not s.xyz:
            return 0
        xyz, ts, it = np.concatenate(s.xyz), np.concatenate(s.t), np.concatenate(s.intensity)
        keep = ts <= t
        self._sessions[int(session)] = fresh = _Session([xyz[keep]], [ts[keep]], [it[keep]])
        if self.cap is not None and keep.any():
            self._thin(xyz[keep], fresh)  # rebuild the counts; all fit (they were kept before)
        dropped = int((~keep).sum())
        self.stats.points_kept -= dropped
        return dropped

    @property
    def sessions(self) -> list[int]:
        return sorted(self._sessions)

    def model(self, sessions=None, thin_across_sessions: bool = True) -> PointModel:
        """The merged model (earlier sessions first); the per-voxel cap is applied across sessions too."""
        ids = [i for i in (self.sessions if sessions is None else sessions) if i in self._sessions and self._sessions[i].xyz]
        if not ids:
            return PointModel(np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.uint16), np.zeros(0, np.float32) if self._any_intensity else None)
        xyz = np.concatenate([a for i in ids for a in self._sessions[i].xyz])
        t = np.concatenate([a for i in ids for a in self._sessions[i].t])
        inten = np.concatenate([a for i in ids for a in self._sessions[i].intensity])
        sid = np.concatenate([np.full(sum(len(a) for a in self._sessions[i].xyz), i, np.uint16) for i in ids])
        if self.cap is not None and len(ids) > 1 and thin_across_sessions:
            rank, *_ = _cap_ranks(self._keys(xyz))
            keep = rank < self.cap
            xyz, t, inten, sid = xyz[keep], t[keep], inten[keep], sid[keep]
        return PointModel(xyz, t, sid, inten if self._any_intensity else None)


class FrameStore:
    """Frames kept in their sensor frame until their final poses are known.

    Fused positioning (aerotraj.slam.posegraph) smooths the whole trajectory: a loop closure at
    the origin moves every pose of its session, so the model is assembled at the end from the
    smoothed poses. Adding points under the pose at arrival and moving them later would need the
    points per frame anyway (a voxel-thinned model has no per-frame structure left), so the frames
    themselves are kept, in a spill file of float32 (16 bytes a point with intensity), not in
    memory: a 20-minute flight at 10 Hz is gigabytes of points.
    """

    def __init__(self, path):
        from pathlib import Path

        self.path = Path(path)
        self._file = open(self.path, "wb")
        self._index: list[tuple[int, int, float, int, int]] = []  # key, session, t, offset (bytes), points
        self._offset = 0

    def __len__(self) -> int:
        return len(self._index)

    def add(self, key: int, points, session: int = 0, t: float = 0.0, intensity=None) -> None:
        pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
        inten = np.zeros(len(pts), np.float32) if intensity is None else np.ascontiguousarray(intensity, dtype=np.float32).reshape(-1)
        require(len(inten) == len(pts), "intensity", inten.shape, f"need one value per point ({len(pts)})")
        self._file.write(pts.tobytes())
        self._file.write(inten.tobytes())
        self._index.append((int(key), int(session), float(t), self._offset, len(pts)))
        self._offset += 16 * len(pts)

    def frames(self):
        """(key, session, t, points (n, 3) float32, intensity (n,) float32) in the order added."""
        self._file.flush()
        if not self._offset:
            return
        data = np.memmap(self.path, dtype=np.float32, mode="r", shape=(self._offset // 4,))
        for key, session, t, offset, n in self._index:
            a = offset // 4
            yield key, session, t, np.array(data[a : a + 3 * n]).reshape(n, 3), np.array(data[a + 3 * n : a + 4 * n])
        del data

    def close(self, remove: bool = True) -> None:
        self._file.close()
        if remove:
            self.path.unlink(missing_ok=True)
