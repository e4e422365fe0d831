"""The spill file of a model whose frames move at the end: each frame's kept points in the sensor
frame on disk (float32), with the frame's key, session, time and current pose, placed at their
final poses in one compiled pass (aerotraj.model.assemble). Written here: a flat file and a loop
of a few lines; nothing in the stack keeps per-frame point blocks on disk for re-posing.
"""

from __future__ import annotations

from pathlib import Path

import numba
import numpy as np


def rigid(T: np.ndarray) -> bool:
    return T.shape == (4, 4) and bool(np.isfinite(T).all()) and np.allclose(T[3], [0, 0, 0, 1]) and np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-6)


@numba.njit(cache=True, nogil=True)
def _place(data, starts, counts, M, xyz, intensity):
    """Spilled frames (from `starts[f]` in `data`: `counts[f]` float32 points, then as many
    intensities) through their poses `M[f]` (3x4), one after the other into `xyz` and `intensity`."""
    o = 0
    for f in range(len(starts)):
        a, n = starts[f], counts[f]
        for i in range(n):
            x, y, z = np.float64(data[a + 3 * i]), np.float64(data[a + 3 * i + 1]), np.float64(data[a + 3 * i + 2])
            for r in range(3):
                xyz[o + i, r] = M[f, r, 0] * x + M[f, r, 1] * y + M[f, r, 2] * z + M[f, r, 3]
            intensity[o + i] = data[a + 3 * n + i]
        o += n


class Spill:
    """The kept points of each frame in the sensor frame, in a file of float32 (its points, then
    their intensities: 16 bytes a point), with the frame's key, session, time and current pose: a
    long flight's points wait on disk, not in memory."""

    def __init__(self, path):
        self.path = Path(path)
        self._file = open(self.path, "wb")
        self._end = 0  # float32 values written
        self.key: list[int] = []
        self.session: list[int] = []
        self.t: list[float] = []
        self.start: list[int] = []  # in float32 values
        self.n: list[int] = []
        self.poses: list[np.ndarray] = []
        self.live: list[bool] = []  # False: dropped (drift) or its new pose was bad
        self.across: list[np.ndarray] = []  # per frame: its points under the cap across sessions

    def add(self, key: int, session: int, t: float, pose: np.ndarray, pts: np.ndarray, inten: np.ndarray, across: np.ndarray) -> None:
        self._file.write(np.ascontiguousarray(pts, np.float32).tobytes())
        self._file.write(np.ascontiguousarray(inten, np.float32).tobytes())
        self.key.append(key)
        self.session.append(session)
        self.t.append(t)
        self.start.append(self._end)
        self.n.append(len(pts))
        self.poses.append(pose.copy())
        self.live.append(True)
        self.across.append(across)
        self._end += 4 * len(pts)

    def across_of(self, frames: np.ndarray) -> np.ndarray:
        return np.concatenate([self.across[f] for f in frames]) if len(frames) else np.zeros(0, bool)

    def set_across(self, frames: np.ndarray, across: np.ndarray) -> None:
        for f, a in zip(frames, np.split(across, np.cumsum([self.n[f] for f in frames])[:-1])):
            self.across[f] = a

    def of(self, *sessions: int) -> np.ndarray:
        """Indices of the live frames of `sessions`, sessions in order, each in arrival order."""
        sid, live = np.array(self.session, int), np.array(self.live, bool)
        picks = np.flatnonzero(live & np.isin(sid, sessions))
        return picks[np.argsort(sid[picks], kind="stable")]

    def drop_after(self, session: int, t: float) -> int:
        """Frames of `session` later than t leave; their point count."""
        gone = [f for f in self.of(session) if self.t[f] > t]
        for f in gone:
            self.live[f] = False
        return sum(self.n[f] for f in gone)

    def repose(self, poses) -> tuple[int, int]:
        """Each live frame to `poses[key]`; (frames, points) left out for a bad pose."""
        frames = points = 0
        for f in np.flatnonzero(self.live):
            T = np.asarray(poses[self.key[f]], dtype=np.float64)
            if rigid(T):
                self.poses[f] = T.copy()
            else:
                self.live[f] = False
                frames, points = frames + 1, points + self.n[f]
        return frames, points

    def place(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The frames' points at their current poses: xyz, time, intensity, session."""
        self._file.flush()
        counts = np.array(self.n, np.int64)[frames] if len(frames) else np.zeros(0, np.int64)
        xyz, inten = np.empty((int(counts.sum()), 3)), np.empty(int(counts.sum()), np.float32)
        if len(xyz):
            data = np.memmap(self.path, dtype=np.float32, mode="r", shape=(self._end,))
            M = np.ascontiguousarray(np.array(self.poses)[frames, :3, :])
            _place(data, np.array(self.start, np.int64)[frames], counts, M, xyz, inten)
            del data
        t = np.repeat(np.array(self.t, np.float64)[frames], counts) if len(frames) else np.zeros(0)
        sid = np.repeat(np.array(self.session, np.uint16)[frames], counts) if len(frames) else np.zeros(0, np.uint16)
        return xyz, t, inten, sid

    def close(self) -> None:
        self._file.close()
        self.path.unlink(missing_ok=True)
