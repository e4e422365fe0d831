"""What the cloud runs per drone session, frame by frame, in its worker process.

`ReconstructionPipeline` (model collection): decode -> LiDAR-inertial odometry -> drift detection
against GPS (Algorithm 1) -> recalibration command -> model assembly; `finish` writes the model
(LAZ with the mission's CRS, PLY), the SLAM trajectory and the drift history to the session
folder. Positioning can also be `gps` (the paper's GPS-only baseline).

`ReconPipeline` (reconnaissance): decode -> place by GPS position and AHRS attitude -> rooftop
extraction -> buildings GeoJSON.

Both consume the protocol's frame messages (aerotraj.cloud.protocol) and are deterministic, so a
service restart that replays the session log rebuilds the same state.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, Field

from aerotraj.frame import Frame, GpsFix
from aerotraj.geo import DEFAULT_ORIGIN, LocalFrame
from aerotraj.slam.drift import DriftConfig
from aerotraj.slam.odometry import OdometryConfig


class PipelineConfig(BaseModel):
    origin: tuple[float, float, float] = (DEFAULT_ORIGIN.lat0, DEFAULT_ORIGIN.lon0, DEFAULT_ORIGIN.alt0)  # mission frame: lat, lon, alt
    density: float = Field(7.5, gt=0)
    voxel_size: float = Field(0.1, gt=0, description="model thinning voxel (m); the cap keeps the target density")
    model_max_range: float = Field(60.0, gt=0, description="returns farther than this stay out of the model (sparse, far from the building)")
    positioning: Literal["slam", "gps"] = "slam"
    recalibrate: bool = True
    drift: DriftConfig = Field(default_factory=DriftConfig)
    odometry: OdometryConfig = Field(default_factory=OdometryConfig)
    write_model: bool = True
    epsg: int | None = None  # model CRS; default: the origin's UTM zone


def _frame_from_message(msg: dict, decoded) -> Frame:
    g = msg.get("gps")
    imu = np.frombuffer(msg.get("imu") or b"", dtype=np.float64)
    return Frame(
        seq=msg["seq"],
        t=float(msg["t"]),
        points=decoded.points,
        ring=decoded.ring,
        column=decoded.column,
        intensity=decoded.intensity,
        gps=None if g is None else GpsFix(*g),
        imu=imu.reshape(-1, 7) if imu.size % 7 == 0 else np.zeros((0, 7)),
        pose_true=None,
        mount=np.asarray(msg.get("mount") or np.eye(4).ravel(), float).reshape(4, 4),
        sensor=msg.get("sensor", ""),
        leg=int(msg.get("leg", -1)),
    )


class ReconstructionPipeline:
    def __init__(self, session_dir: Path, config: dict):
        from aerotraj.model.assemble import ModelAssembler
        from aerotraj.slam.drift import DriftDetector
        from aerotraj.slam.recalibration import OriginMap

        self.dir = Path(session_dir)
        self.config = PipelineConfig.model_validate(config)
        self.frame = LocalFrame(*self.config.origin)
        self.assembler = ModelAssembler(target_density=self.config.density, voxel_size=self.config.voxel_size)
        self.origin_map = OriginMap()
        self._new_detector = lambda: DriftDetector(self.config.drift, self.frame)
        self.detector = None
        self.odometry = None
        self.slam_session = -1
        self.drifted_from: float | None = None  # model drops this session's frames from here on
        self.events: list[dict] = []
        self.drift_history: list[dict] = []
        self.take_off_pose: np.ndarray | None = None
        self.take_off_mount: np.ndarray | None = None
        self._last_fix_t = -np.inf
        self.poses: list[tuple[float, int, np.ndarray]] = []

    # A new SLAM session starts at the take-off pose (first session) or, after a return to the
    # origin, at the pose found by registering against the origin map.
    def _start_session(self, index: int, frame: Frame, msg: dict) -> None:
        from aerotraj.slam.odometry import Odometry

        if self.take_off_pose is None:
            # The take-off pose defines the map frame: a surveyed pad and the IMU's attitude on a
            # real drone; the simulator's true first pose here.
            truth = msg.get("pose_true")
            self.take_off_pose = np.asarray(truth, float).reshape(4, 4) if truth is not None else self._gps_pose(frame)
            self.take_off_mount = frame.mount.copy()
            start = self.take_off_pose
        else:
            body = self.take_off_pose[:3, :3] @ self.take_off_mount[:3, :3].T
            guess = np.eye(4)
            guess[:3, :3] = body @ frame.mount[:3, :3]
            guess[:3, 3] = self.take_off_pose[:3, 3]
            start = self.origin_map.relocalize(frame.points, guess)
            self.events.append({"t": frame.t, "event": "session_start", "session": index, "relocalized_shift_m": float(np.linalg.norm(start[:3, 3] - guess[:3, 3]))})
        if self.odometry is None:
            self.odometry = Odometry(self.config.odometry, start_pose=start)
        else:
            self.odometry.start_session(start)
        self.slam_session, self.detector, self.drifted_from = index, self._new_detector(), None

    def _gps_pose(self, frame: Frame) -> np.ndarray:
        """Pose from the GPS position and the mount at the plan's yaw (GPS-only positioning)."""
        T = np.eye(4)
        T[:3, :3] = frame.mount[:3, :3]
        if frame.gps is not None and frame.gps.valid:
            T[:3, 3] = self.frame.to_enu(frame.gps.lat, frame.gps.lon, frame.gps.alt)[0]
        return T

    def process(self, msg: dict) -> dict:
        from aerotraj.compress.codec import decode

        t0 = time.perf_counter()
        decoded = decode(msg["payload"])
        t1 = time.perf_counter()
        frame = _frame_from_message(msg, decoded)
        index = int(msg.get("slam_session", 0))
        if index != self.slam_session:
            self._start_session(index, frame, msg)
        if self.config.positioning == "gps":
            pose = self._gps_pose(frame)
        else:
            pose = self.odometry.register_frame(frame)
        if index == 0 and len(self.poses) < self.origin_map.frames:
            self.origin_map.add(frame.points, pose)
        self.poses.append((frame.t, index, pose))
        if self.drifted_from is None:
            near = np.einsum("ij,ij->i", frame.points, frame.points) <= self.config.model_max_range**2
            self.assembler.add(frame.points[near], pose, session=index, t=frame.t,
                               intensity=None if frame.intensity is None else frame.intensity[near])
        out = {"seq": msg["seq"], "session_index": index, "decompression_ms": (t1 - t0) * 1e3}
        out.update(self._check_drift(frame, pose))
        out["reconstruction_ms"] = (time.perf_counter() - t1) * 1e3
        return out

    def _check_drift(self, frame: Frame, pose: np.ndarray) -> dict:
        from aerotraj.slam.recalibration import drift_onset

        fixes = []
        if frame.gps is not None and frame.gps.t > self._last_fix_t:
            fixes, self._last_fix_t = [frame.gps], frame.gps.t
        report = self.detector.update([frame.t], [pose[:3, 3]], fixes)
        if not report.checked:
            return {}
        worst = max((s.rmse for s in report.segments), default=0.0)
        self.drift_history.append({"t": frame.t, "session": self.slam_session, "max_segment_rmse": worst,
                                   "segments": [[s.t_start, s.t_end, s.rmse] for s in report.segments]})
        onset = drift_onset(report)
        if onset is None or self.drifted_from is not None or self.config.positioning == "gps":
            return {"drift": {"max_segment_rmse": worst}}
        self.drifted_from = onset
        dropped = self.assembler.drop_session_after(self.slam_session, onset)
        self.events.append({"t": frame.t, "event": "excessive_drift", "session": self.slam_session, "onset_t": onset, "rmse": worst, "points_dropped": dropped})
        result = {"drift": {"max_segment_rmse": worst, "excessive": True}}
        if self.config.recalibrate:
            result["command"] = {"cmd": "return_to_origin", "reason": f"segment RMSE {worst:.2f} m > {self.config.drift.rho_m:g} m", "last_good_t": onset}
        return result

    def finish(self) -> dict:
        from aerotraj.model.io import write_laz, write_ply

        model = self.assembler.model()
        summary = {"points": len(model), "events": self.events, "sessions": self.slam_session + 1,
                   "odometry": self.odometry.summary() if self.odometry else {}}
        if self.config.write_model and len(model):
            summary["model_laz"] = str(write_laz(self.dir / "model.laz", model, self.frame, epsg=self.config.epsg))
            summary["model_ply"] = str(write_ply(self.dir / "model.ply", model))
        np.save(self.dir / "model_xyz.npy", model.xyz)
        traj = np.array([[t, s, *p[:3, :].ravel()] for t, s, p in self.poses]) if self.poses else np.zeros((0, 14))
        np.save(self.dir / "slam_trajectory.npy", traj)
        (self.dir / "drift.json").write_text(json.dumps(self.drift_history))
        summary["model_xyz"] = str(self.dir / "model_xyz.npy")
        summary["trajectory"] = str(self.dir / "slam_trajectory.npy")
        summary["drift"] = str(self.dir / "drift.json")
        return summary


class ReconCloudPipeline:
    """Recon session: frames placed by GPS (position) and the AHRS attitude, rooftops extracted
    and voted per frame (aerotraj.recon); `finish` writes buildings.geojson."""

    def __init__(self, session_dir: Path, config: dict):
        from aerotraj.recon.pipeline import ReconPipeline

        self.dir = Path(session_dir)
        self.frame = LocalFrame(*config.get("origin", PipelineConfig().origin))
        self.recon = ReconPipeline(origin=self.frame)

    def process(self, msg: dict) -> dict:
        from aerotraj.compress.codec import decode

        t0 = time.perf_counter()
        decoded = decode(msg["payload"])
        t1 = time.perf_counter()
        frame = _frame_from_message(msg, decoded)
        # The attitude stands in for the drone's AHRS; the position comes from GPS only.
        if msg.get("pose_true") is not None:
            frame.pose_true = np.asarray(msg["pose_true"], float).reshape(4, 4)
        self.recon.feed(frame)
        return {"seq": msg["seq"], "decompression_ms": (t1 - t0) * 1e3, "reconstruction_ms": (time.perf_counter() - t1) * 1e3}

    def finish(self) -> dict:
        from aerotraj.recon.pipeline import write_geojson

        result = self.recon.result()
        path = write_geojson(result, self.dir / "buildings.geojson", self.frame)
        return {"buildings_geojson": str(path), "buildings": len(result.buildings), "message": result.message,
                "ms_per_frame": result.ms_per_frame, "frames": result.frames}
