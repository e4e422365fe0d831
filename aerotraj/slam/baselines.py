"""Baselines of the paper's comparisons, with the same frame-step API as `Odometry`.

* `KissIcpOdometry`: unmodified KISS-ICP 1.3.0 (`kiss_icp.kiss_icp.KissICP`) with its default
  configuration (`kiss_icp.config.load_config(None)`: 100 m range, 1 m voxels, adaptive threshold).
  The only settings touched are the thread count (one core, for the timing) and the start pose
  (KISS-ICP starts at the identity; its poses are mapped into the world by the session pose).
  Frames with per-point times get them, and KISS-ICP deskews with its own constant-velocity model
  (it normalises the times over the sweep and moves every point to the sweep's last one by its last
  frame-to-frame motion); its pose and deskewed points are then moved back to the frame's stamp by
  the same model, so its trajectory is compared at the same times as the others'.
* `GpsOdometry`: GPS-only positioning. Position = the GPS fix in the local ENU frame, moved from
  the body origin to the sensor by the mount; attitude = the plan's yaw (the drone never yaws
  within a tour) with roll and pitch from the gravity direction in the frame's accelerometer
  samples, then the body <- sensor mount. Frames without a valid fix hold the last pose.

Bad input is handled as in `Odometry`: non-finite or non-increasing frame times are skipped and
counted, NaN points dropped; neither baseline emits a NaN.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.linalg import expm, logm
from scipy.spatial.transform import Rotation

from aerotraj.frame import Frame
from aerotraj.geo import DEFAULT_ORIGIN, LocalFrame
from aerotraj.trajectory import Trajectory

log = logging.getLogger(__name__)


class _FrameStepper:
    """Trajectory bookkeeping and the time checks shared by the baselines."""

    def __init__(self):
        self.stats = {"frames": 0, "skipped_out_of_order": 0, "skipped_bad_time": 0, "nan_points_dropped": 0, "held": 0}
        self._t: list[float] = []
        self._poses: list[np.ndarray] = []
        self._last_t = -np.inf

    def _accept_time(self, frame: Frame) -> bool:
        self.stats["frames"] += 1
        t = float(frame.t)
        if not np.isfinite(t):
            self.stats["skipped_bad_time"] += 1
            log.warning("frame %s: time %r is not finite; skipped", frame.seq, frame.t)
            return False
        if t <= self._last_t:
            self.stats["skipped_out_of_order"] += 1
            log.warning("frame %s: time %.3f s is not after %.3f s; skipped", frame.seq, t, self._last_t)
            return False
        return True

    def _record(self, t: float, pose: np.ndarray) -> np.ndarray:
        self._last_t = t
        self._t.append(t)
        self._poses.append(pose.copy())
        return pose.copy()

    @property
    def trajectory(self) -> Trajectory:
        if not self._t:
            return Trajectory(np.zeros(0), np.zeros((0, 4, 4)))
        return Trajectory(np.array(self._t), np.array(self._poses))


class KissIcpOdometry(_FrameStepper):
    """Unmodified KISS-ICP behind `register_frame(frame) -> world <- sensor`."""

    def __init__(self, start_pose: np.ndarray | None = None, num_threads: int = 1):
        super().__init__()
        self._threads = num_threads
        self.last_points = np.zeros((0, 3), np.float32)  # the last frame's points at its stamp (KISS-ICP's deskew)
        self.start_session(np.eye(4) if start_pose is None else start_pose)

    def start_session(self, pose: np.ndarray) -> None:
        from kiss_icp.config import load_config
        from kiss_icp.kiss_icp import KissICP

        config = load_config(None)
        config.registration.max_num_threads = self._threads
        self.config = config
        self._pipeline = KissICP(config)
        self._session_pose = np.asarray(pose, float).copy()

    def register_frame(self, frame: Frame) -> np.ndarray:
        self.last_points = frame.points
        if not self._accept_time(frame):
            return self._poses[-1].copy() if self._poses else self._session_pose.copy()
        pts = np.asarray(frame.points, dtype=np.float64).reshape(-1, 3)
        finite = np.isfinite(pts).all(axis=1)
        self.stats["nan_points_dropped"] += int((~finite).sum())
        pts = pts[finite]
        if len(pts) == 0:
            # KISS-ICP has no motion model to fall back on here; hold the pose.
            self.stats["held"] += 1
            pose = self._poses[-1] if self._poses else self._session_pose
            return self._record(float(frame.t), pose)
        times = None if frame.point_time is None else np.asarray(frame.point_time, float)[finite]
        delta = self._pipeline.last_delta.copy()
        deskewed, _ = self._pipeline.register_frame(pts, times if times is not None else np.zeros(0))
        pose = self._session_pose @ self._pipeline.last_pose
        if times is not None and len(times) and times.max() > times.min():
            # sensor(last point) <- sensor(stamp) under KISS-ICP's model: exp((s0 - 1) log(delta)).
            s0 = -times.min() / (times.max() - times.min())
            end_from_stamp = np.real(expm((s0 - 1.0) * np.real(logm(delta))))
            pose = pose @ end_from_stamp
            stamp_from_end = np.linalg.inv(end_from_stamp)
            self.last_points = (deskewed @ stamp_from_end[:3, :3].T + stamp_from_end[:3, 3]).astype(np.float32)
        else:
            self.last_points = np.asarray(deskewed, np.float32)
        if not np.isfinite(pose).all():
            self.stats["held"] += 1
            pose = self._poses[-1] if self._poses else self._session_pose
        return self._record(float(frame.t), pose)


def body_rotation(imu: np.ndarray, yaw: float) -> np.ndarray:
    """World <- body attitude from what the drone measures: the heading `yaw` (the drone never yaws
    within a tour) with roll and pitch from the gravity direction in the accelerometer samples
    `imu` (IMU_COLUMNS; the specific force points up in the body frame when not accelerating)."""
    imu = np.asarray(imu, float).reshape(-1, 7)
    imu = imu[np.isfinite(imu).all(axis=1)]
    R_yaw = Rotation.from_euler("z", yaw).as_matrix()
    if len(imu) == 0:
        return R_yaw
    f = imu[:, 1:4].mean(axis=0)
    roll = np.arctan2(f[1], f[2])
    pitch = np.arctan2(-f[0], np.hypot(f[1], f[2]))
    return R_yaw @ Rotation.from_euler("xyz", [roll, pitch, 0.0]).as_matrix()


FIX_MAX_AGE_S = 1.0  # a fix older than this relative to its frame does not place it


def gps_pose(frame: Frame, geo: LocalFrame, yaw: float = 0.0) -> np.ndarray | None:
    """World <- sensor from the frame's GPS position, the body heading `yaw` (rad, ENU), roll and
    pitch from its accelerometer samples (`body_rotation`), and its mount (the antenna at the body
    origin: the mount's lever arm applied); None without a fresh valid fix."""
    g = frame.gps
    if g is None or not g.valid or not abs(frame.t - g.t) <= FIX_MAX_AGE_S:
        return None
    body = np.eye(4)
    body[:3, :3] = body_rotation(frame.imu, yaw)
    body[:3, 3] = geo.to_enu(g.lat, g.lon, g.alt)[0]
    mount = np.asarray(frame.mount, float)
    return body @ mount if np.isfinite(mount).all() else body


class GpsOdometry(_FrameStepper):
    """GPS-only positioning behind `register_frame(frame) -> world <- sensor`."""

    def __init__(self, origin: LocalFrame = DEFAULT_ORIGIN, yaw: float = 0.0):
        super().__init__()
        self.origin = origin
        self.yaw = float(yaw)

    def start_session(self, pose: np.ndarray) -> None:
        """GPS has no session state; kept so all estimators share one interface."""

    def register_frame(self, frame: Frame) -> np.ndarray:
        if not self._accept_time(frame):
            return self._poses[-1].copy() if self._poses else np.eye(4)
        pose = gps_pose(frame, self.origin, self.yaw)
        if pose is None:
            self.stats["held"] += 1
            return self._record(float(frame.t), self._poses[-1] if self._poses else np.eye(4))
        return self._record(float(frame.t), pose)
