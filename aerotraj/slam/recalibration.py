"""Recalibration (paper, "Drift Estimation and Re-calibration"): decide to return to the origin,
close the loop there, and start a new SLAM session.

Decision: the first drift check of a session that reports an imperfect region triggers one
return-to-origin command for that session. The frames from the start of the first imperfect
segment on are dropped from the model (not re-aligned): their poses are the drifted ones, and a
segment-wise re-alignment onto GPS would import GPS's metre-level error into a centimetre-level
model. The planner then re-plans the cells those frames were meant to cover.

Loop closure: the new session's first frame, taken at the origin, is registered (GICP,
small_gicp) against the map the first session built there before any drift, starting from the
origin pose with the new LiDAR mount; that registered pose starts the new session.
"""

from __future__ import annotations

import numpy as np

from aerotraj.frame import Frame
from aerotraj.slam.drift import DriftReport


def drift_onset(report: DriftReport) -> float | None:
    """Start time of the earliest imperfect region, or None when drift is not excessive."""
    if not report.imperfect:
        return None
    return float(min(r.t_start for r in report.imperfect))


class OriginMap:
    """World points seen around the origin at the start of the first session."""

    def __init__(self, resolution: float = 0.3, frames: int = 10):
        self.resolution, self.frames = resolution, frames
        self._parts: list[np.ndarray] = []
        self._target = None

    @property
    def complete(self) -> bool:
        return len(self._parts) >= self.frames

    def add(self, points: np.ndarray, pose: np.ndarray) -> None:
        if not self.complete:
            self._parts.append(np.asarray(points, float) @ pose[:3, :3].T + pose[:3, 3])
            self._target = None

    def relocalize(self, points: np.ndarray, guess: np.ndarray, max_correspondence: float = 1.5) -> np.ndarray:
        """Pose of a scan taken near the origin (world <- sensor), refined from `guess`; the guess
        itself when the scan does not register."""
        import small_gicp

        if not self._parts or len(points) < 200:
            return guess
        if self._target is None:
            self._target = small_gicp.preprocess_points(np.concatenate(self._parts), downsampling_resolution=self.resolution, num_threads=1)
        target, tree = self._target
        source, _ = small_gicp.preprocess_points(np.asarray(points, float), downsampling_resolution=self.resolution, num_threads=1)
        result = guess
        # Coarse then fine: the guess is off by the drone's hover error and the mount change.
        for dist in (max_correspondence * 2, max_correspondence, max_correspondence / 3):
            r = small_gicp.align(target, source, tree, init_T_target_source=result, registration_type="GICP",
                                 max_correspondence_distance=dist, num_threads=1, max_iterations=30)
            T = np.asarray(r.T_target_source)
            if not np.isfinite(T).all() or r.num_inliers < 0.3 * source.size():
                return guess
            result = T
        if np.linalg.norm(result[:3, 3] - guess[:3, 3]) > 3.0:
            return guess
        return result


class OriginAnchor:
    """The map frame's anchor: the take-off pose and mount, and the origin map built from the
    first session's first frames, against which a later session's first frame is relocalised."""

    def __init__(self):
        self.pose: np.ndarray | None = None
        self.mount: np.ndarray | None = None
        self.map = OriginMap()

    @property
    def known(self) -> bool:
        return self.pose is not None

    def set(self, pose: np.ndarray, mount: np.ndarray) -> None:
        self.pose, self.mount = np.asarray(pose, float).copy(), np.asarray(mount, float).copy()

    def guess(self, mount: np.ndarray) -> np.ndarray:
        """The take-off position with the take-off body attitude under `mount`."""
        body = self.pose[:3, :3] @ self.mount[:3, :3].T
        guess = np.eye(4)
        guess[:3, :3] = body @ np.asarray(mount, float)[:3, :3]
        guess[:3, 3] = self.pose[:3, 3]
        return guess

    def relocalize(self, points: np.ndarray, mount: np.ndarray) -> tuple[np.ndarray, bool]:
        """(pose, found): the scan registered against the origin map, or the guess when it does not."""
        guess = self.guess(mount)
        pose = self.map.relocalize(points, guess)
        return pose, not np.array_equal(pose, guess)


def take_off_pose(frame: Frame) -> np.ndarray | None:
    """World <- sensor at take-off from what the drone knows on the pad (`frame.take_off`: the
    surveyed LiDAR position, the compass heading, roll and pitch from gravity); the frame's mount
    turns the body into the sensor. None when the frame carries no take-off state."""
    from scipy.spatial.transform import Rotation

    state = frame.take_off
    if state is None:
        return None
    body = np.eye(4)
    body[:3, :3] = Rotation.from_euler("z", state.yaw).as_matrix() @ Rotation.from_euler("xyz", [state.roll, state.pitch, 0.0]).as_matrix()
    pose = body @ np.asarray(frame.mount, float)
    pose[:3, 3] = state.position
    return pose


def take_off_gyro_bias(frame: Frame) -> np.ndarray | None:
    """The gyro bias the drone measured standing on the pad (body frame, rad/s), for the odometry
    to start from; None when the frame carries no take-off state or one without it (zeros)."""
    state = frame.take_off
    if state is None or not any(state.gyro_bias):
        return None
    return np.asarray(state.gyro_bias, float)


def session_start_pose(frame: Frame, geo) -> np.ndarray:
    """Where a flight's first session starts: the take-off state the frame carries; without one (a
    recorded bag) the GPS fix, tilted by gravity in the accelerometer, heading 0 (no compass
    reading); without a fix either, the mission frame's origin under the mount."""
    from aerotraj.slam.baselines import gps_pose

    start = take_off_pose(frame)
    if start is None:
        start = gps_pose(frame, geo)
    if start is None:
        start = np.eye(4)
        start[:3, :3] = np.asarray(frame.mount, float)[:3, :3]
    return start
