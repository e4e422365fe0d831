"""The SLAM-side drift trigger: the current scan against the walls as they were mapped a while ago.

GPS (aerotraj.slam.drift) sees drift only above its own metre-level error. The LiDAR sees
centimetres: a drone circling a building keeps the walls it mapped 15-40 s ago in view, and
registering the current scan, at the pose the positioning gave it, against a submap of those
older keyframes at the poses they were given then measures how far the pose has moved against
the map since, i.e. the drift accumulated over that interval. A clean odometry moves a few
centimetres over it; a faulty one (a stuck IMU bias, a registration sliding along a wall, a jump)
moves decimetres.

* **Keyframes**: a frame's points (at its stamp, as the positioning left them) downsampled, with
  their pose, every `keyframe_distance` / `keyframe_angle`; those older than `max_age_s` go.
* **Check** (on a keyframe, at most every `check_period_s`): the reference is the `submap_keyframes` newest keyframes at
  least `min_age_s` old, inserted at their poses into a Gaussian voxel map (small_gicp VGICP, as
  the odometry's); the current frame is registered against it from its own pose.
* **Residual**: the registration's correction. Only what the reference constrains counts
  (degeneracy): the translation is projected onto the eigen-directions of the registration's
  translational information (`information_scale` times small_gicp's Hessian) whose 1-sigma is at
  most `max_sigma_m` (along a long flat wall the slide is not measured, so it cannot alarm);
  the rotation is the correction's angle when the rotational block is that well conditioned too.
  A registration matching too little of the scan is no verdict.
* **Verdict**: `confirm` consecutive checks over `threshold_m` or `threshold_rad` fire. The onset
  is extrapolated back along the translation residual's growth over those checks (a drift that
  grows linearly started where it would be zero), never earlier than the first one's newest
  reference keyframe (the map is known good up to there) nor later than that check.
* **Reach**: a registration captures offsets up to about a map voxel, so the trigger is for drift
  that grows by less than that between checks (decimetres per second); faster faults are seen by
  the GPS tests within seconds anyway.

Fed by the frame loop beside the GPS check; both lead to the same return-to-origin.
Written here: small_gicp registers; the keyframe window and the degeneracy-aware verdict are ours.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial.transform import Rotation


class RevisitConfig(BaseModel):
    """The SLAM-side trigger's settings; metres, radians, seconds."""

    model_config = ConfigDict(extra="forbid")

    enabled: bool = Field(False, description="run the trigger in the frame loop (its verdict recalibrates as the GPS one does)")
    check_period_s: float = Field(2.0, gt=0, description="register against the reference at most this often (SLAM time)")
    min_age_s: float = Field(15.0, gt=0, description="reference keyframes are at least this old: the drift over this long is what is measured")
    max_age_s: float = Field(40.0, gt=0, description="keyframes older than this are dropped (the reference is at most min_age_s plus a few keyframes old)")
    submap_keyframes: int = Field(5, ge=1, description="keyframes in the reference submap")
    keyframe_distance: float = Field(2.0, gt=0)
    keyframe_angle: float = Field(0.1, gt=0)
    downsampling_resolution: float = Field(1.0, gt=0, description="voxel of the scans registered (as the reference's Gaussians): decimetres need no finer")
    map_voxel_resolution: float = Field(1.0, gt=0, description="voxel of the reference's Gaussians (VGICP), as the odometry's map")
    num_neighbors: int = Field(10, ge=5)
    max_correspondence_distance: float = Field(2.0, gt=0, description="wide enough for the drift to be measured (a metre and more)")
    min_points: int = Field(200, ge=10)
    min_inlier_fraction: float = Field(0.3, gt=0, le=1, description="registrations matching less of the scan give no verdict")
    information_scale: float = Field(0.02, gt=0, description="scale from small_gicp's Hessian to information (1/m², 1/rad²), as the odometry's")
    max_sigma_m: float = Field(0.05, gt=0, description="a translation direction counts when the registration pins it this well (1-sigma)")
    max_sigma_rad: float = Field(0.002, gt=0, description="the rotation counts when every rotation direction is pinned this well")
    threshold_m: float = Field(0.2, gt=0, description="constrained translation residual that is drift")
    threshold_rad: float = Field(0.005, gt=0, description="rotation residual that is drift")
    confirm: int = Field(2, ge=1, description="consecutive checks over a threshold that fire")


@dataclass
class RevisitCheck:
    """One check: the residual along the constrained directions, how many there were, and the verdict."""

    t: float
    reference_t: float  # the newest reference keyframe's time
    residual_m: float
    residual_rad: float | None  # None: the rotation was not pinned well enough to judge
    constrained_axes: int
    inliers: float  # share of the scan's points matched
    excessive: bool
    onset_t: float | None = None  # set on the check that fires


@dataclass
class _Keyframe:
    t: float
    pose: np.ndarray
    cloud: object  # small_gicp.PointCloud with covariances, sensor frame


class RevisitMonitor:
    """The trigger over one SLAM session; feed every posed frame to `update`."""

    def __init__(self, config: RevisitConfig | None = None):
        import small_gicp

        self._sg = small_gicp
        self.config = config or RevisitConfig()
        self._keyframes: deque[_Keyframe] = deque()
        self._last_check_t = -np.inf
        self._over: list[RevisitCheck] = []  # the current run of checks over a threshold
        self.checks: list[RevisitCheck] = []
        self.fired: RevisitCheck | None = None
        self.cpu_s = 0.0  # this thread's CPU time in `update`

    def update(self, t: float, points: np.ndarray, pose: np.ndarray) -> RevisitCheck | None:
        """The frame at time t (sensor-frame points, world <- sensor pose); a check when it is a
        keyframe and one is due."""
        c0 = time.thread_time()
        c = self.config
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        pts = pts[np.isfinite(pts).all(axis=1)]
        while self._keyframes and t - self._keyframes[0].t > c.max_age_s:
            self._keyframes.popleft()
        check = None
        if len(pts) >= c.min_points and self._is_keyframe(pose):  # checks run on keyframes: one preprocessing serves both
            cloud, _ = self._sg.preprocess_points(pts, downsampling_resolution=c.downsampling_resolution, num_neighbors=c.num_neighbors, num_threads=1)
            if t - self._last_check_t >= c.check_period_s:
                check = self._check(t, cloud, pose)
            self._keyframes.append(_Keyframe(float(t), np.asarray(pose, float).copy(), cloud))
        self.cpu_s += time.thread_time() - c0
        return check

    def _is_keyframe(self, pose: np.ndarray) -> bool:
        if not self._keyframes:
            return True
        last = self._keyframes[-1].pose
        turn = np.linalg.norm(Rotation.from_matrix(last[:3, :3].T @ pose[:3, :3]).as_rotvec())
        return bool(np.linalg.norm(pose[:3, 3] - last[:3, 3]) >= self.config.keyframe_distance or turn >= self.config.keyframe_angle)

    def _check(self, t: float, source, pose: np.ndarray) -> RevisitCheck | None:
        c = self.config
        reference = [k for k in self._keyframes if t - k.t >= c.min_age_s][-c.submap_keyframes :]
        if not reference:
            return None
        self._last_check_t = t
        target = self._sg.GaussianVoxelMap(c.map_voxel_resolution)
        for k in reference:
            target.insert(k.cloud, k.pose)
        r = self._sg.align(target, source, init_T_target_source=np.asarray(pose, float), max_correspondence_distance=c.max_correspondence_distance,
                           num_threads=1, max_iterations=30)
        T, H = np.asarray(r.T_target_source), np.asarray(r.H)
        inliers = r.num_inliers / max(source.size(), 1)
        if not (np.isfinite(T).all() and np.isfinite(H).all()) or inliers < c.min_inlier_fraction:
            self._over = []
            return None
        check = self._verdict(t, reference[-1].t, pose, T, H, inliers)
        self.checks.append(check)
        return check

    def _verdict(self, t: float, reference_t: float, pose: np.ndarray, T: np.ndarray, H: np.ndarray, inliers: float) -> RevisitCheck:
        """The residual along what the registration pins down, and whether it fires."""
        c = self.config
        info = c.information_scale * 0.5 * (H + H.T)  # small_gicp: over T exp(delta), delta = [rotation, translation] (sensor frame)
        lam, vec = np.linalg.eigh(info[3:, 3:])
        pinned = lam >= c.max_sigma_m**-2
        dp = pose[:3, :3].T @ (pose[:3, 3] - T[:3, 3])  # how far the pose sits off the map, sensor frame
        residual_m = float(np.linalg.norm(vec[:, pinned].T @ dp))
        rot_ok = np.linalg.eigvalsh(info[:3, :3]).min() >= c.max_sigma_rad**-2
        residual_rad = float(np.linalg.norm(Rotation.from_matrix(T[:3, :3].T @ pose[:3, :3]).as_rotvec())) if rot_ok else None
        over = residual_m > c.threshold_m or (residual_rad is not None and residual_rad > c.threshold_rad)
        check = RevisitCheck(float(t), float(reference_t), residual_m, residual_rad, int(pinned.sum()), float(inliers), False)
        self._over = self._over + [check] if over else []
        if len(self._over) >= c.confirm and self.fired is None:
            check.excessive, check.onset_t = True, self._onset(self._over)
            self.fired = check
        return check

    @staticmethod
    def _onset(over: list[RevisitCheck]) -> float:
        """Where the residual, extrapolated back linearly from the checks over the threshold, is zero;
        within [the first one's reference time, the first one's time]."""
        first, last = over[0], over[-1]
        rate = (last.residual_m - first.residual_m) / max(last.t - first.t, 1e-9)
        back = last.t - last.residual_m / rate if rate > 0 else -np.inf
        return float(np.clip(back, first.reference_t, first.t))
