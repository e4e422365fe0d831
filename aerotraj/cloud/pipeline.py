"""What the cloud runs per drone session, frame by frame, in its worker process.

`ReconstructionPipeline` (model collection): decode -> LiDAR-inertial odometry -> drift detection
against GPS (Algorithm 1) -> recalibration command -> model assembly; `finish` writes the model
(LAZ with the mission's CRS, PLY), the SLAM trajectory and the drift history to the session
folder. With `slam` positioning (the default) each session's poses are refined at `finish` by a
keyframe pose graph with loop edges between the views of the same walls (aerotraj.slam.refine);
drift detection runs on the online poses, as the drone needs it. Positioning can also be `gps`
(the paper's GPS-only baseline) or `fused`: the odometry, gravity, GPS (with its bias) and the
origin loop closures in an iSAM2 pose graph (aerotraj.slam.posegraph). Refined and fused modes
keep each frame in its sensor frame (model.FrameStore, a spill file) and assemble the model at
`finish` from the final poses: a loop corrects poses after the fact, which poses fixed at
arrival could not follow.
Bad input (non-finite or backward times and seqs, NaN points, a bad mount, GPS outages and jumps)
is skipped and counted (`skipped`, events, log warnings); no NaN reaches the model.

`ReconPipeline` (reconnaissance): decode -> place by GPS position and AHRS attitude -> rooftop
extraction -> buildings GeoJSON.

Both consume the protocol's frame messages (aerotraj.cloud.protocol) and are deterministic, so a
service restart that replays the session log rebuilds the same state.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from aerotraj.frame import Frame, GpsFix
from aerotraj.geo import DEFAULT_ORIGIN, LocalFrame
from aerotraj.slam.drift import DriftConfig
from aerotraj.slam.odometry import OdometryConfig
from aerotraj.slam.posegraph import PoseGraphConfig
from aerotraj.slam.refine import RefineConfig

log = logging.getLogger(__name__)


class DriftInjection(BaseModel):
    """An odometry fault for tests and benchmarks: from `start_t` on, the odometry's output pose of
    the listed SLAM sessions is turned by `yaw_rate` (rad/s, about where it was at `start_t`) and
    moved by `velocity` (m/s), growing with time, as a drifting odometry's would be. The odometry
    itself runs unchanged; everything downstream (drift detection, pose graph, model) sees it. The
    refinement re-estimates the odometry's own keyframes, so its correction leaves the injected
    error in."""

    model_config = ConfigDict(extra="forbid")

    start_t: float
    yaw_rate: float = 0.0
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sessions: list[int] = [0]


class PipelineConfig(BaseModel):
    origin: tuple[float, float, float] = (DEFAULT_ORIGIN.lat0, DEFAULT_ORIGIN.lon0, DEFAULT_ORIGIN.alt0)  # mission frame: lat, lon, alt
    density: float = Field(7.5, gt=0)
    voxel_size: float = Field(0.05, gt=0, description="model thinning voxel (m): one point per voxel keeps ~400 points/m², so completeness is not set by the thinning")
    model_max_range: float = Field(60.0, gt=0, description="returns farther than this stay out of the model (sparse, far from the building)")
    positioning: Literal["slam", "gps", "fused"] = Field("slam", description="fused: odometry + GPS + origin loop closures in a pose graph (aerotraj.slam.posegraph)")
    recalibrate: bool = True
    drift: DriftConfig = Field(default_factory=DriftConfig)
    odometry: OdometryConfig = Field(default_factory=OdometryConfig)
    write_model: bool = True
    epsg: int | None = None  # model CRS; default: the origin's UTM zone
    posegraph: PoseGraphConfig = Field(default_factory=PoseGraphConfig)
    refine: RefineConfig = Field(default_factory=RefineConfig)
    closure_radius_m: float = Field(10.0, gt=0, description="fused: a session's last frame this close to the take-off point is relocalised as a loop closure")
    inject_drift: DriftInjection | None = Field(None, description="tests and benchmarks: a growing odometry error")
    rerun: str | None = None  # live view (aerotraj.viz.view_target): "spawn", a viewer URL or FILE.rrd ({session} = session folder)


def _frame_from_message(msg: dict, decoded) -> Frame:
    g = msg.get("gps")
    imu = np.frombuffer(msg.get("imu") or b"", dtype=np.float64)
    mount = np.asarray(msg.get("mount") or np.eye(4).ravel(), float).ravel()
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
        mount=mount.reshape(4, 4) if mount.size == 16 else np.full((4, 4), np.nan),  # a bad one is replaced in _clean
        sensor=msg.get("sensor", ""),
        leg=int(msg.get("leg", -1)),
    )


class ReconstructionPipeline:
    def __init__(self, session_dir: Path, config: dict):
        from aerotraj.model.assemble import FrameStore, ModelAssembler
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
        self.skipped: dict[str, int] = {}  # what bad input was left out, by reason
        self.drift_history: list[dict] = []
        self._last_check = (None, 0.0)  # the detector's latest report (handled once) and its worst RMSE
        self.take_off_pose: np.ndarray | None = None
        self.take_off_mount: np.ndarray | None = None
        self._last_fix_t = -np.inf
        self._last_t, self._last_seq = -np.inf, -1
        self._mount = np.eye(4)
        self.poses: list[tuple[float, int, np.ndarray]] = []
        fused = self.config.positioning == "fused"
        self.graph = None
        if fused:
            from aerotraj.slam.posegraph import PoseGraph

            self.graph = PoseGraph(self.config.posegraph)
        self._refining = self.config.positioning == "slam" and self.config.refine.enabled
        self._keyframes: dict[int, list] = {}  # refining: session -> its odometry keyframes
        self.store = FrameStore(self.dir / "frames.spill") if fused or self._refining else None
        self._dropped_after: dict[int, float] = {}  # stored frames: session -> drift onset (frames after it stay out)
        self._anchor: np.ndarray | None = None  # the next session's known start pose
        self._session_end: tuple[int, Frame] | None = None  # (graph index, frame) of the session's latest frame
        self._drift_pivot: dict[int, np.ndarray] = {}
        if self.config.rerun is not None:
            from aerotraj.viz import view_target

            self.view = view_target(self.config.rerun, self.dir.name, max_frame_points=20_000)
        else:
            self.view = None

    def _skip(self, reason: str, frame: Frame, event: bool = True) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1
        if event:
            log.warning("frame %s at t=%s: %s; skipped", frame.seq, frame.t, reason)
            self.events.append({"t": float(frame.t) if np.isfinite(frame.t) else None, "event": "frame_skipped", "seq": int(frame.seq), "reason": reason})

    def _origin_guess(self, frame: Frame) -> np.ndarray:
        """The take-off position with the take-off body attitude under this frame's mount."""
        body = self.take_off_pose[:3, :3] @ self.take_off_mount[:3, :3].T
        guess = np.eye(4)
        guess[:3, :3] = body @ frame.mount[:3, :3]
        guess[:3, 3] = self.take_off_pose[:3, 3]
        return guess

    # A new SLAM session starts at the take-off pose (first session) or, after a return to the
    # origin, at the pose found by registering against the origin map.
    def _start_session(self, index: int, frame: Frame, pose_true: np.ndarray | None) -> None:
        from aerotraj.slam.odometry import Odometry

        if self.take_off_pose is None:
            # The take-off pose defines the map frame: a surveyed pad and the IMU's attitude on a
            # real drone; the simulator's true first pose here.
            self.take_off_pose = pose_true if pose_true is not None and np.isfinite(pose_true).all() else self._gps_pose(frame, hold=False)
            self.take_off_mount = frame.mount.copy()
            start = self._anchor = self.take_off_pose
        else:
            self._close_at_origin()
            guess = self._origin_guess(frame)
            start = self.origin_map.relocalize(frame.points, guess)
            found = not np.array_equal(start, guess)  # relocalize hands the guess back when the scan does not register
            self._anchor = start if found else None
            self.events.append({"t": frame.t, "event": "session_start", "session": index, "relocalized": found,
                                "relocalized_shift_m": float(np.linalg.norm(start[:3, 3] - guess[:3, 3]))})
        if self.odometry is None:
            self.odometry = Odometry(self.config.odometry, start_pose=start)
        else:
            self._keep_keyframes()
            self.odometry.start_session(start)
        self.slam_session, self.detector, self.drifted_from = index, self._new_detector(), None

    def _close_at_origin(self) -> None:
        """Fused: the session's last frame, if taken back at the origin, is relocalised against the
        origin map and anchors the graph there (the loop closure)."""
        if self.graph is None or self._session_end is None:
            return
        index, frame = self._session_end
        self._session_end = None
        here = self.poses[-1][2]  # the online fused pose of the session's last frame
        if np.linalg.norm(here[:3, 3] - self.take_off_pose[:3, 3]) > self.config.closure_radius_m:
            return
        guess = self._origin_guess(frame)
        pose = self.origin_map.relocalize(frame.points, guess)
        if np.array_equal(pose, guess):
            self.events.append({"t": frame.t, "event": "loop_closure_failed", "session": self.slam_session})
            return
        self.graph.anchor(index, pose)
        self.events.append({"t": frame.t, "event": "loop_closure", "session": self.slam_session,
                            "correction_m": float(np.linalg.norm(here[:3, 3] - pose[:3, 3]))})

    def _gps_pose(self, frame: Frame, hold: bool = True) -> np.ndarray | None:
        """Pose from the GPS position and the mount at the plan's yaw (GPS-only positioning); None
        when the frame has no valid fix from the last second (`hold`: else the origin)."""
        T = np.eye(4)
        T[:3, :3] = frame.mount[:3, :3]
        g = frame.gps
        if g is not None and g.valid and abs(frame.t - g.t) <= 1.0:
            T[:3, 3] = self.frame.to_enu(g.lat, g.lon, g.alt)[0]
        elif hold:
            return None
        return T

    def _clean(self, frame: Frame) -> None:
        """Drop non-finite points (keeping ring/column/intensity in step), IMU rows and a bad mount."""
        # A whole-array sum is non-finite if any value is (or it overflows): the per-point mask,
        # 25x slower, only then.
        if np.isfinite(frame.points.sum()) and (frame.intensity is None or np.isfinite(np.sum(frame.intensity))):
            finite = None
        else:
            finite = np.isfinite(frame.points).all(axis=1)
            if frame.intensity is not None:
                finite &= np.isfinite(frame.intensity)
        if finite is not None and not finite.all():
            self.skipped["nonfinite_points"] = self.skipped.get("nonfinite_points", 0) + int((~finite).sum())
            log.info("frame %s: %d non-finite points dropped", frame.seq, int((~finite).sum()))
            frame.points = frame.points[finite]
            for name in ("ring", "column", "intensity"):
                if getattr(frame, name) is not None:
                    setattr(frame, name, np.asarray(getattr(frame, name))[finite])
        if len(frame.imu) and not np.isfinite(frame.imu).all():
            self._skip("nonfinite_imu_rows", frame, event=False)
            frame.imu = frame.imu[np.isfinite(frame.imu).all(axis=1)]
        m = np.asarray(frame.mount, float)
        if m.shape != (4, 4) or not np.isfinite(m).all() or not np.allclose(m[:3, :3] @ m[:3, :3].T, np.eye(3), atol=1e-6):
            self._skip("bad_mount", frame)
            frame.mount = self._mount.copy()
        self._mount = frame.mount.copy()
        if not len(frame.points):
            self._skip("empty_frame", frame, event=False)

    def _inject(self, pose: np.ndarray, t: float, session: int) -> np.ndarray:
        """`inject_drift`: the odometry's pose with the configured growing error."""
        d = self.config.inject_drift
        if d is None or session not in d.sessions or t < d.start_t:
            return pose
        pivot = self._drift_pivot.setdefault(session, pose[:3, 3].copy())
        tau = t - d.start_t
        c, s = np.cos(d.yaw_rate * tau), np.sin(d.yaw_rate * tau)
        Rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        out = pose.copy()
        out[:3, :3] = Rz @ pose[:3, :3]
        out[:3, 3] = pivot + Rz @ (pose[:3, 3] - pivot) + np.asarray(d.velocity) * tau
        return out

    def _fuse(self, frame: Frame, pose: np.ndarray, index: int, registered: bool) -> np.ndarray:
        g, gps = frame.gps, None
        if g is not None and g.valid and np.isfinite(g.t):
            gps = (g.t, self.frame.to_enu(g.lat, g.lon, g.alt)[0])
        R_m, t_m = frame.mount[:3, :3], frame.mount[:3, 3]
        imu = frame.imu[:, 1:4] if len(frame.imu) else None
        force = None if imu is None else R_m.T @ imu.mean(axis=0)  # body -> sensor frame
        anchor, self._anchor = self._anchor, None
        fused = self.graph.add_frame(frame.t, pose, index, registered=registered, anchor=anchor, gps=gps,
                                     gps_lever=-R_m.T @ t_m, specific_force=force)
        self._session_end = (len(self.graph) - 1, frame)
        return fused

    def process(self, msg: dict) -> dict:
        from aerotraj.compress.codec import decode

        t0 = time.perf_counter()
        decoded = decode(msg["payload"])
        t1 = time.perf_counter()
        frame = _frame_from_message(msg, decoded)
        truth = msg.get("pose_true")
        truth = np.asarray(truth, float).reshape(4, 4) if truth is not None and len(truth) == 16 else None
        out, pose = self.process_frame(frame, int(msg.get("slam_session", 0)), truth)
        out["decompression_ms"] = (t1 - t0) * 1e3
        out["reconstruction_ms"] = (time.perf_counter() - t1) * 1e3
        if self.view is not None and pose is not None:  # after the timing: the view is not part of the reconstruction
            self.view.log_pipeline_frame(self, frame, pose, out)
        return out

    def process_frame(self, frame: Frame, index: int = 0, pose_true: np.ndarray | None = None) -> tuple[dict, np.ndarray | None]:
        """One decoded frame of SLAM session `index`; returns (result for the drone, pose used or None).

        Bad input is skipped and counted in `skipped` (frame-level skips also as events and log
        warnings): a frame whose time is not finite or not after the last one, whose seq or session
        goes backwards, non-finite points, IMU rows or mount; in gps mode a frame without a fresh
        valid fix stays out of the model."""
        out = {"seq": frame.seq, "session_index": index}
        t = float(frame.t)
        reason = ("time_not_finite" if not np.isfinite(t) else "time_not_increasing" if t <= self._last_t
                  else "seq_not_increasing" if frame.seq <= self._last_seq else "session_went_back" if index < self.slam_session else None)
        if reason is not None:
            self._skip(reason, frame)
            out["skipped"] = reason
            return out, None
        self._last_t, self._last_seq = t, int(frame.seq)
        self._clean(frame)
        if index != self.slam_session:
            self._start_session(index, frame, pose_true)
        if self.config.positioning == "gps":
            pose = self._gps_pose(frame)
            if pose is None:
                self._skip("no_gps_fix", frame, event=False)
                out["skipped"] = "no_gps_fix"
                return out, None
        else:
            registered = self.odometry.stats["registered"]
            pose = self._inject(self.odometry.register_frame(frame), t, index)
            if self.graph is not None:
                pose = self._fuse(frame, pose, index, self.odometry.stats["registered"] > registered)
        if index == 0 and len(self.poses) < self.origin_map.frames:
            self.origin_map.add(frame.points, pose)
        self.poses.append((t, index, pose))
        if self.drifted_from is None and len(frame.points):
            near = np.einsum("ij,ij->i", frame.points, frame.points) <= self.config.model_max_range**2
            intensity = None if frame.intensity is None else frame.intensity[near]
            if self.store is not None:
                self.store.add(len(self.poses) - 1, frame.points[near], index, t, intensity)
            else:
                self.assembler.add(frame.points[near], pose, session=index, t=t, intensity=intensity)
        out.update(self._check_drift(frame, pose))
        return out, pose

    def _check_drift(self, frame: Frame, pose: np.ndarray) -> dict:
        from aerotraj.slam.recalibration import drift_onset

        fixes = []
        if frame.gps is not None and frame.gps.t > self._last_fix_t:
            fixes, self._last_fix_t = [frame.gps], frame.gps.t
        report = self.detector.update([frame.t], [pose[:3, 3]], fixes)
        if not report.checked:
            return {}
        if report is self._last_check[0]:  # no check ran (not due): the last one's figure, handled already
            return {"drift": {"max_segment_rmse": self._last_check[1]}}
        worst = max((s.rmse for s in report.segments), default=0.0)
        self._last_check = (report, worst)
        self.drift_history.append({"t": frame.t, "session": self.slam_session, "max_segment_rmse": worst,
                                   "segments": [[s.t_start, s.t_end, s.rmse] for s in report.segments]})
        onset = drift_onset(report)
        if onset is None or self.drifted_from is not None or self.config.positioning == "gps":
            return {"drift": {"max_segment_rmse": worst}}
        self.drifted_from = onset
        if self.store is not None:
            self._dropped_after[self.slam_session] = onset
        else:
            self.assembler.drop_session_after(self.slam_session, onset)
        dropped = sum(1 for ft, s, _ in self.poses if s == self.slam_session and ft > onset)
        self.events.append({"t": frame.t, "event": "excessive_drift", "session": self.slam_session, "onset_t": onset, "rmse": worst,
                            "frames_dropped": dropped})
        result = {"drift": {"max_segment_rmse": worst, "excessive": True}}
        if self.config.recalibrate:
            result["command"] = {"cmd": "return_to_origin", "reason": f"segment RMSE {worst:.2f} m > {self.config.drift.rho_m:g} m", "last_good_t": onset}
        return result

    def _keep_keyframes(self) -> None:
        if self._refining and self.odometry is not None:
            self._keyframes[self.slam_session] = self.odometry.keyframes

    def _final_poses(self) -> list[dict]:
        """Fused: close the last session at the origin and take the smoothed poses. Refining: each
        session's poses moved by its refined keyframes. Returns what the refinement did, per session."""
        if self.graph is not None:
            self._close_at_origin()
            self.poses = [(float(t), int(s), P) for t, s, P in zip(self.graph.times, self.graph.sessions, self.graph.poses())]
            return []
        from aerotraj.slam.refine import correct_poses, refine_keyframes

        self._keep_keyframes()
        t = np.array([p[0] for p in self.poses])
        sessions = np.array([p[1] for p in self.poses])
        poses = np.array([p[2] for p in self.poses]).reshape(-1, 4, 4)
        done = []
        for session, keyframes in self._keyframes.items():
            result = refine_keyframes(keyframes, self.config.refine)
            mine = sessions == session
            before = np.array([k.pose for k in keyframes]).reshape(-1, 4, 4)
            poses[mine] = correct_poses(t[mine], poses[mine], [k.t for k in keyframes], before, result.poses)
            done.append({"session": session, **result.summary()})
        self.poses = [(float(a), int(b), P) for a, b, P in zip(t, sessions, poses)]
        return done

    def _assemble_stored(self) -> None:
        """Place every kept frame by its final pose."""
        for key, session, t, points, intensity in self.store.frames():
            if t > self._dropped_after.get(session, np.inf):
                continue
            self.assembler.add(points, self.poses[key][2], session=session, t=t, intensity=intensity)
        self.store.close()

    def finish(self) -> dict:
        from aerotraj.model.io import write_laz, write_ply

        refined = []
        if self.store is not None:
            odometry = self.odometry.trajectory if self.odometry else None
            refined = self._final_poses()
            self._assemble_stored()
            if odometry is not None and len(odometry):
                np.save(self.dir / "odometry_trajectory.npy", np.column_stack([odometry.t, odometry.poses[:, :3, :].reshape(-1, 12)]))
        model = self.assembler.model()
        if self.view is not None:
            self.view.finish_pipeline(model)
        summary = {"points": len(model), "events": self.events, "sessions": self.slam_session + 1, "skipped": self.skipped,
                   "odometry": self.odometry.summary() if self.odometry else {}}
        if self._refining:
            summary["refine"] = refined
        if self.graph is not None:
            summary["posegraph"] = {k: v for k, v in self.graph.summary().items() if k != "config"}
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
