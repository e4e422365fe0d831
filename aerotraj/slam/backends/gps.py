"""`gps`: GPS-only positioning, the paper's GPS baseline.

Position = the frame's GPS fix in the mission's ENU frame; attitude = the frame's mount (the
drone never yaws within a tour). A frame without a valid fix from the last second is not placed.
Drift is measured against GPS as in the other modes, but GPS against itself is never acted on.
A rolling sweep's points are placed at their own times: moved along the velocity of the last two
fixes (the attitude being the mount's, there is no rotation to undo).
"""

from __future__ import annotations

import numpy as np

from aerotraj.frame import Frame
from aerotraj.geo import LocalFrame
from aerotraj.slam.backends.base import Positioning

FIX_MAX_AGE_S = 1.0  # a fix older than this relative to its frame does not place it


def gps_pose(frame: Frame, geo: LocalFrame) -> np.ndarray | None:
    """World <- sensor from the frame's GPS position and its mount; None without a fresh valid fix."""
    g = frame.gps
    if g is None or not g.valid or not abs(frame.t - g.t) <= FIX_MAX_AGE_S:
        return None
    T = np.eye(4)
    T[:3, :3] = frame.mount[:3, :3]
    T[:3, 3] = geo.to_enu(g.lat, g.lon, g.alt)[0]
    return T


class GpsPositioning(Positioning):
    name = "gps"
    drift_recalibrates = False
    gps_heading = False
    _fixes: tuple = ()  # the last two distinct fixes: (t, ENU position)

    def start_session(self, index: int, frame: Frame, start: np.ndarray, anchored: bool) -> None:
        """GPS has no session state."""

    def pose(self, frame: Frame) -> np.ndarray | None:
        pose = gps_pose(frame, self.context.geo)
        if pose is None:
            return None
        if not self._fixes or frame.gps.t > self._fixes[-1][0]:
            self._fixes = (*self._fixes[-1:], (frame.gps.t, pose[:3, 3].copy()))
        if frame.point_time is not None:
            from aerotraj.slam.deskew import deskew_placed

            velocity = np.zeros(3)
            if len(self._fixes) == 2 and 0 < self._fixes[1][0] - self._fixes[0][0] <= 2 * FIX_MAX_AGE_S:
                velocity = (self._fixes[1][1] - self._fixes[0][1]) / (self._fixes[1][0] - self._fixes[0][0])
            deskew_placed(frame, pose, velocity, np.zeros((0, 7)))  # the attitude is the mount's: nothing turns
        return pose
