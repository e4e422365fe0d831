"""`Trajectory`: timestamps and SE(3) poses, the common currency of simulator, SLAM and GPS.

Modelled on evo's PoseTrajectory3D (timestamps + (N, 4, 4) poses), kept minimal; converters to and
from evo live with the code that needs evo.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Trajectory:
    t: np.ndarray  # (N,) seconds
    poses: np.ndarray  # (N, 4, 4) world <- body (or sensor; the producer says which)

    def __post_init__(self):
        self.t = np.asarray(self.t, dtype=float).reshape(-1)
        self.poses = np.asarray(self.poses, dtype=float).reshape(-1, 4, 4)
        if len(self.t) != len(self.poses):
            raise ValueError(f"Trajectory: {len(self.t)} timestamps but {len(self.poses)} poses")

    @classmethod
    def from_positions(cls, t, positions) -> "Trajectory":
        positions = np.asarray(positions, dtype=float).reshape(-1, 3)
        poses = np.repeat(np.eye(4)[None], len(positions), axis=0)
        poses[:, :3, 3] = positions
        return cls(t, poses)

    def __len__(self) -> int:
        return len(self.t)

    @property
    def positions(self) -> np.ndarray:
        return self.poses[:, :3, 3]

    @property
    def path_length(self) -> float:
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum()) if len(self) > 1 else 0.0

    def select(self, index) -> "Trajectory":
        return Trajectory(self.t[index], self.poses[index])

    @classmethod
    def load_kitti(cls, path, rate_hz: float = 10.0) -> "Trajectory":
        """KITTI odometry format: one 3x4 row-major matrix per line; no timestamps, so frames at `rate_hz`."""
        m = np.loadtxt(path).reshape(-1, 3, 4)
        poses = np.repeat(np.eye(4)[None], len(m), axis=0)
        poses[:, :3, :] = m
        return cls(np.arange(len(m)) / rate_hz, poses)

    @classmethod
    def load_tum(cls, path) -> "Trajectory":
        """TUM format: t x y z qx qy qz qw per line."""
        from scipy.spatial.transform import Rotation

        d = np.loadtxt(path, comments="#").reshape(-1, 8)
        poses = np.repeat(np.eye(4)[None], len(d), axis=0)
        poses[:, :3, :3] = Rotation.from_quat(d[:, 4:8]).as_matrix()
        poses[:, :3, 3] = d[:, 1:4]
        return cls(d[:, 0], poses)
