"""Assembling the 3D model from posed frames, incrementally, as SLAM delivers them.

Each frame's points (sensor frame) go to the world through its 4x4 world <- sensor pose and are
kept per SLAM session. Thinning keeps the model small without going below the target density: a
voxel grid of edge `voxel_size` keeps at most k = ceil(sqrt(2) * density * voxel_size²) points per
voxel (first come, first kept). A plane cuts a cube in at most sqrt(2) * edge² of area, so any
voxel that a surface crosses keeps at least `density` points per m² of that surface, or all the
points it had. Only voxels over the cap lose points; sparse regions are never thinned.

Non-finite points (NaN / inf in the sensor frame or after the pose) are skipped and counted; a frame
with a non-finite or non-rigid pose is skipped whole. Per-voxel counts are dense uint8 blocks of
16³ voxels behind a dict of blocks, written here because no library offers an incremental capped
voxel filter (Open3D's voxel_down_sample keeps one averaged point per voxel and is not incremental;
a dict per voxel, and Open3D's core HashMap, measured 3-5x slower per frame).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from aerotraj.errors import require

_BLOCK = 4  # log2 of a count block's edge in voxels: 16³ voxels, 4 KiB of uint8 counts
_BITS = 17  # per axis for the block index: ±2^16 blocks (±52 km at 0.05 m voxels)
_OFF = 1 << (_BITS - 1)
_LOCAL = (1 << (3 * _BLOCK)) - 1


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
    """Points kept per voxel, as dense uint8 blocks of 16³ voxels found through a dict of blocks:
    Python work per frame is per block touched (~100), not per voxel (~30,000)."""

    def __init__(self, cap: int):
        self.cap = cap
        self.slot: dict[int, int] = {}
        self.counts = np.zeros((64, _LOCAL + 1), dtype=np.uint8)

    def admit(self, keys: np.ndarray) -> np.ndarray:
        """Mask of the points (by key, in arrival order) that still fit under the cap; counts them."""
        rank, inverse, uniq, n = _cap_ranks(keys)
        blocks = uniq >> (3 * _BLOCK)
        first = np.flatnonzero(np.concatenate([[True], blocks[1:] != blocks[:-1]]))
        slots = np.array([self.slot.setdefault(b, len(self.slot)) for b in blocks[first].tolist()], dtype=np.int64)
        if len(self.slot) > len(self.counts):
            grown = np.zeros((2 * len(self.slot), _LOCAL + 1), dtype=np.uint8)
            grown[: len(self.counts)] = self.counts
            self.counts = grown
        row = np.repeat(slots, np.diff(np.append(first, len(uniq))))
        col = uniq & _LOCAL
        have = self.counts[row, col].astype(np.int64)
        room = np.maximum(self.cap - have, 0)
        self.counts[row, col] = have + np.minimum(n, room)
        return rank < room[inverse]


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
        ok = np.isfinite(pts).all(axis=1)
        world = np.where(ok[:, None], pts, 0.0) @ T[:3, :3].T + T[:3, 3]
        ok &= (np.abs(world) < ((_OFF - 1) << _BLOCK) * self.voxel_size).all(axis=1)  # inside the key range
        self.stats.points_nonfinite += int((~ok).sum())
        inten = None if intensity is None else np.asarray(intensity, dtype=np.float32).reshape(-1)
        if inten is not None:
            require(len(inten) == len(pts), "intensity", inten.shape, f"need one value per point ({len(pts)})")
            ok &= np.isfinite(inten)
            self._any_intensity = True
        world = world[ok]
        inten = None if inten is None else inten[ok]
        s = self._sessions.setdefault(int(session), _Session())
        if self.cap is not None and len(world):
            keep = self._thin(world, s)
            self.stats.points_thinned += int((~keep).sum())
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
