"""The positioning interface: what the frame loop asks of any way of placing frames.

A backend turns each frame into a world <- sensor pose, starts a new session at a known pose
after a return to the origin, and at the end may move every pose (a refinement, a smoothed pose
graph). A backend whose poses change at the end is `deferred`: the frame loop keeps the frames
and assembles the model from the final poses then.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from aerotraj.frame import Frame
from aerotraj.geo import LocalFrame
from aerotraj.slam.odometry import OdometryConfig
from aerotraj.slam.posegraph import PoseGraphConfig
from aerotraj.slam.recalibration import OriginAnchor
from aerotraj.slam.refine import RefineConfig
from aerotraj.slam.session_align import SessionAlignConfig


class DriftInjection(BaseModel):
    """An odometry fault for tests and benchmarks: from `start_t` seconds after a listed SLAM
    session's first frame on, the odometry's output pose is turned by `yaw_rate` (rad/s, about where it was then) and
    moved by `velocity` (m/s), growing with time, as a drifting odometry's would be. The odometry
    itself runs unchanged; everything downstream (drift detection, pose graph, model) sees it. The
    refinement re-estimates the odometry's own keyframes, so its correction leaves the injected
    error in."""

    model_config = ConfigDict(extra="forbid")

    start_t: float
    yaw_rate: float = 0.0
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sessions: list[int] = [0]


class PositioningConfig(BaseModel):
    """The settings every backend may read (each reads its own sections)."""

    odometry: OdometryConfig = Field(default_factory=OdometryConfig)
    refine: RefineConfig = Field(default_factory=RefineConfig)
    posegraph: PoseGraphConfig = Field(default_factory=PoseGraphConfig)
    session_align: SessionAlignConfig = Field(default_factory=SessionAlignConfig, description="slam: each later session aligned onto the earlier ones at the end (aerotraj.slam.session_align)")
    closure_radius_m: float = Field(10.0, gt=0, description="fused: a session's last frame this close to the take-off point is relocalised as a loop closure")
    inject_drift: DriftInjection | None = Field(None, description="tests and benchmarks: a growing odometry error")


@dataclass
class Context:
    """What a backend shares with the frame loop: the mission frame, the take-off anchor and the
    event list the loop reports."""

    geo: LocalFrame
    anchor: OriginAnchor
    events: list[dict] = field(default_factory=list)


class Positioning:
    """Base of the backends. Subclasses set `name` and implement `start_session` and `pose`."""

    name: ClassVar[str] = ""
    deferred: ClassVar[bool] = False  # poses move at `finish`: the loop assembles the model then
    drift_recalibrates: ClassVar[bool] = True  # False: drift is measured but never acted on (GPS against GPS)
    gps_heading: ClassVar[bool] = True  # the loop moves the result by the GPS track's placement correction (False: the backend uses GPS itself)

    def __init__(self, config: PositioningConfig, context: Context):
        self.config, self.context = config, context

    def start_session(self, index: int, frame: Frame, start: np.ndarray, anchored: bool) -> None:
        """Session `index` starts at `start` (world <- sensor); `anchored`: that pose is known (the
        take-off pose, or the origin relocalisation succeeded), not only guessed."""
        raise NotImplementedError

    def pose(self, frame: Frame) -> np.ndarray | None:
        """World <- sensor for this frame at its stamp, or None when this backend cannot place it.
        A backend that deskews replaces `frame.points` with the points at the stamp and clears
        `frame.point_time`; the loop's later stages (origin map, model) use them."""
        raise NotImplementedError

    def finish(self, t: np.ndarray, sessions: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, dict]:
        """The final poses of all frames (given the online ones) and what to add to the summary."""
        return poses, {}

    @property
    def online_trajectory(self):
        """The poses as they were estimated frame by frame (a Trajectory), when this backend has them."""
        return None

    def summary(self) -> dict:
        """What the session summary reports of this backend."""
        return {}


class DriftInjector:
    """Applies `PositioningConfig.inject_drift` to an odometry's output poses."""

    def __init__(self, injection: DriftInjection | None):
        self.injection = injection
        self._pivot: dict[int, np.ndarray] = {}

    def __call__(self, pose: np.ndarray, t: float, session: int) -> np.ndarray:
        d = self.injection
        if d is None or session not in d.sessions or t < d.start_t:
            return pose
        pivot = self._pivot.setdefault(session, pose[:3, 3].copy())
        tau = t - d.start_t
        c, s = np.cos(d.yaw_rate * tau), np.sin(d.yaw_rate * tau)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        out = pose.copy()
        out[:3, :3] = Rz @ pose[:3, :3]
        out[:3, 3] = pivot + Rz @ (pose[:3, 3] - pivot) + np.asarray(d.velocity) * tau
        return out


class OdometryPositioning(Positioning):
    """Shared by the backends built on aerotraj's LiDAR-inertial odometry: one odometry across
    sessions (its IMU biases carry over), the configured drift injection on its output."""

    def __init__(self, config: PositioningConfig, context: Context):
        super().__init__(config, context)
        self.odometry = None
        self.session = -1
        self._session_t0 = 0.0
        self._inject = DriftInjector(config.inject_drift)

    def start_session(self, index: int, frame: Frame, start: np.ndarray, anchored: bool) -> None:
        from aerotraj.slam.odometry import Odometry
        from aerotraj.slam.recalibration import take_off_gyro_bias

        bias = take_off_gyro_bias(frame)  # a take-off: the bias measured on the pad; else it carries over
        if self.odometry is None:
            self.odometry = Odometry(self.config.odometry, start_pose=start, gyro_bias=bias)
        else:
            self.odometry.start_session(start, gyro_bias=bias)
        self.session, self._session_t0 = index, float(frame.t)

    def _odometry_pose(self, frame: Frame) -> tuple[np.ndarray, bool]:
        """(pose, registered): the odometry's pose with any injected drift, and whether the scan
        registered. The frame's points become the odometry's deskewed ones."""
        before = self.odometry.stats["registered"]
        pose = self._inject(self.odometry.register_frame(frame), float(frame.t) - self._session_t0, self.session)
        if frame.point_time is not None and self.odometry.last_points is not frame.points:
            frame.points, frame.point_time = self.odometry.last_points, None
        return pose, self.odometry.stats["registered"] > before

    @property
    def online_trajectory(self):
        return self.odometry.trajectory if self.odometry is not None else None

    def summary(self) -> dict:
        return {"odometry": self.odometry.summary() if self.odometry else {}}
