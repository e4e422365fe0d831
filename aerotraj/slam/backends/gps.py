"""`gps`: GPS-only positioning, the paper's GPS baseline.

Position = the frame's GPS fix in the mission's ENU frame; attitude = what the drone measures, as
the GPS-only baseline takes it (aerotraj.slam.baselines.body_rotation): the session's start heading
(the take-off compass; the drone never yaws within a tour), roll and pitch from gravity in the
frame's accelerometer samples, then the frame's mount. A frame without a valid fix from the last
second is not placed. Drift is measured against GPS as in the other modes, but GPS against itself
is never acted on. A rolling sweep's points are placed at their own times: moved along the velocity
of the last two fixes (the attitude within a sweep is held: this baseline integrates no gyro).
"""

from __future__ import annotations

import numpy as np

from aerotraj.frame import Frame
from aerotraj.slam.backends.base import Positioning
from aerotraj.slam.baselines import FIX_MAX_AGE_S, gps_pose


class GpsPositioning(Positioning):
    name = "gps"
    drift_recalibrates = False
    gps_heading = False
    _fixes: tuple = ()  # the last two distinct fixes: (t, ENU position)
    _yaw = 0.0  # the session's body heading (rad, ENU), from its start pose

    def start_session(self, index: int, frame: Frame, start: np.ndarray, anchored: bool) -> None:
        """The session's heading is its start pose's (the take-off compass): GPS has no other state."""
        mount = np.asarray(frame.mount, float)[:3, :3]
        body = np.asarray(start, float)[:3, :3] @ (mount.T if np.isfinite(mount).all() else np.eye(3))
        self._yaw = float(np.arctan2(body[1, 0], body[0, 0]))

    def pose(self, frame: Frame) -> np.ndarray | None:
        pose = gps_pose(frame, self.context.geo, self._yaw)
        if pose is None:
            return None
        if not self._fixes or frame.gps.t > self._fixes[-1][0]:
            self._fixes = (*self._fixes[-1:], (frame.gps.t, pose[:3, 3].copy()))
        if frame.point_time is not None:
            from aerotraj.slam.deskew import deskew_placed

            velocity = np.zeros(3)
            if len(self._fixes) == 2 and 0 < self._fixes[1][0] - self._fixes[0][0] <= 2 * FIX_MAX_AGE_S:
                velocity = (self._fixes[1][1] - self._fixes[0][1]) / (self._fixes[1][0] - self._fixes[0][0])
            deskew_placed(frame, pose, velocity, np.zeros((0, 7)))  # the attitude held across the sweep
        return pose
