"""`kiss-icp`: unmodified KISS-ICP (aerotraj.slam.baselines.KissIcpOdometry), the paper's kind of
off-the-shelf LiDAR SLAM baseline, one thread so reruns give the same poses."""

from __future__ import annotations

import numpy as np

from aerotraj.frame import Frame
from aerotraj.slam.backends.base import Positioning


class KissIcpPositioning(Positioning):
    name = "kiss-icp"

    odometry = None

    def start_session(self, index: int, frame: Frame, start: np.ndarray, anchored: bool) -> None:
        from aerotraj.slam.baselines import KissIcpOdometry

        if self.odometry is None:
            self.odometry = KissIcpOdometry(start_pose=start, num_threads=1)
        else:
            self.odometry.start_session(start)

    def pose(self, frame: Frame) -> np.ndarray:
        pose = self.odometry.register_frame(frame)
        if frame.point_time is not None:  # KISS-ICP deskewed it (aerotraj.slam.baselines), dropping what is out of its range
            frame.points, frame.point_time = self.odometry.last_points, None
            frame.ring = frame.column = frame.intensity = None  # no longer one per point
        return pose

    @property
    def online_trajectory(self):
        return self.odometry.trajectory if self.odometry is not None else None

    def summary(self) -> dict:
        return {"odometry": dict(self.odometry.stats) if self.odometry else {}}
