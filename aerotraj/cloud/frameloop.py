"""The one frame loop: frames in -> clean -> pose (a positioning backend) -> drift check -> model.

The cloud pipeline runs it on decoded frames as they arrive, and so do `aerotraj process`, the
parameter sweep, the experiments and the benches, so every figure comes from the same chain. The
backend (aerotraj.slam.backends) is chosen by name; the loop has no branch on which one it is.

Bad input (non-finite or backward times and seqs, NaN points, a bad mount, GPS outages) is
skipped and counted (`skipped`, events, log warnings); no NaN reaches the model. A drift check
that finds an imperfect region drops the session's frames from its onset on and, when
`recalibrate` is set, returns the return-to-origin command for the drone.

The model is assembled as the frames arrive, on a thread of its own beside the frame path (the
voxel thinning's kernel and NumPy's transforms release the GIL), each frame in arrival order, so
the model is the same however fast the thread runs. A backend whose poses move at the end keeps
each frame's thinned points in a spill file in the session folder; the end gives them their final
poses (the GPS track's placement correction included) in one pass. The model keeps the box of the
session's buildings (their footprints as planning knew them) grown by `model_margin`: the rest of
what the LiDAR sees, the surroundings' ground and trees, would be most of its points.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import Field, field_validator

from aerotraj.defaults import DEFAULT_DENSITY
from aerotraj.errors import InputError
from aerotraj.frame import Frame
from aerotraj.geo import DEFAULT_ORIGIN, LocalFrame
from aerotraj.model.interior import InteriorConfig
from aerotraj.slam.backends import Context, PositioningConfig, make_positioning, positioning_names
from aerotraj.slam.drift import DriftConfig
from aerotraj.slam.map_placement import MapPlacementConfig
from aerotraj.slam.placement import TILT_SIGMA_DEG, fix_row
from aerotraj.slam.revisit import RevisitConfig

log = logging.getLogger(__name__)

ASSEMBLY_QUEUE = 64  # frames waiting for the model's thread, at most: past that a frame waits (memory, not a result)


class PipelineConfig(PositioningConfig):
    origin: tuple[float, float, float] = (DEFAULT_ORIGIN.lat0, DEFAULT_ORIGIN.lon0, DEFAULT_ORIGIN.alt0)  # mission frame: lat, lon, alt
    density: float = Field(DEFAULT_DENSITY, gt=0)
    voxel_size: float = Field(0.05, gt=0, description="model thinning voxel (m): one point per voxel keeps ~400 points/m², so completeness is not set by the thinning")
    model_max_range: float = Field(60.0, gt=0, description="returns farther than this stay out of the model (sparse, far from the building)")
    model_margin: float | None = Field(10.0, gt=0, description="m around the session's buildings (interior.solids: the footprints as recon found them) that the model keeps, "
                                        "the box of their outlines grown by this; farther returns (the surroundings' ground and trees, most of what the LiDAR sees) stay out. "
                                        "None, or no solids: everything within model_max_range")
    model_every: int = Field(1, ge=1, description="only every k-th frame (by seq) goes into the model; positioning sees them all")
    positioning: str = Field("slam", description=f"a positioning backend: {', '.join(positioning_names())}")
    detect_drift: bool = Field(True, description="run Algorithm 1 against GPS; off for runs that judge the odometry alone")
    gps_heading: bool = Field(True, description="refine the take-off placement from the GPS track at the end (aerotraj.slam.placement): the heading, and the tilt and position where the receiver is good enough (RTK)")
    take_off_tilt_sigma_deg: float = Field(TILT_SIGMA_DEG, gt=0, description="1-sigma of the take-off roll and pitch from gravity at rest (aerotraj.slam.placement)")
    gps_bias_tau_s: float = Field(120.0, gt=0, description="correlation time of the receiver's bias: fixes count as independent once per this")
    gps_velocity_tau_s: float = Field(1.0, gt=0, description="correlation time of the receiver's Doppler velocity error")
    recon_map: str | None = Field(None, description="the recon session (its id) whose placed map this session's placement is registered onto (aerotraj.slam.map_placement)")
    map_placement: MapPlacementConfig = Field(default_factory=MapPlacementConfig)
    recalibrate: bool = True
    drift: DriftConfig = Field(default_factory=DriftConfig)
    revisit: RevisitConfig = Field(default_factory=RevisitConfig, description="the SLAM-side drift trigger (aerotraj.slam.revisit)")
    interior: InteriorConfig = Field(default_factory=InteriorConfig, description="returns from inside the known buildings leave the model (aerotraj.model.interior)")
    write_model: bool = True
    epsg: int | None = None  # model CRS; default: the origin's UTM zone
    rerun: str | None = None  # live view (aerotraj.viz.view_target): "spawn", a viewer URL or FILE.rrd ({session} = session folder)

    @field_validator("positioning")
    @classmethod
    def _known_positioning(cls, name: str) -> str:
        if name not in positioning_names():
            raise ValueError(f"unknown positioning {name!r}; known: {', '.join(positioning_names())}")
        return name

    @field_validator("recon_map")
    @classmethod
    def _plain_session(cls, name: str | None) -> str | None:
        from aerotraj.cloud.auth import ID_RULE, valid_id

        if name is not None and not valid_id(name):
            raise ValueError(f"recon_map {name[:80]!r}: a session id, {ID_RULE}")
        return name


@dataclass(frozen=True)
class LoopResult:
    """What the loop made: the model and the final poses (time, session, world <- sensor)."""

    model: object  # aerotraj.model.assemble.PointModel
    poses: list
    extra: dict  # the backend's summary (odometry, refine, posegraph)


def _model_region(config: PipelineConfig) -> tuple[np.ndarray, np.ndarray] | None:
    """The (x, y) box the model keeps: the session's solids' outlines grown by `model_margin`."""
    if config.model_margin is None or not config.interior.solids:
        return None
    xy = np.concatenate([np.asarray(s.footprint, float) for s in config.interior.solids])
    return xy.min(axis=0) - config.model_margin, xy.max(axis=0) + config.model_margin


class FrameLoop:
    def __init__(self, config: PipelineConfig, spill_dir: Path | None = None):
        from aerotraj.model.assemble import ModelAssembler
        from aerotraj.slam.recalibration import OriginAnchor

        self.config = config
        self.dir = None if spill_dir is None else Path(spill_dir)  # the session's folder, beside the other sessions'
        self.frame = LocalFrame(*config.origin)
        self.events: list[dict] = []
        self.skipped: dict[str, int] = {}  # what bad input was left out, by reason
        self.drift_history: list[dict] = []
        self.poses: list[tuple[float, int, np.ndarray]] = []
        self.anchor = OriginAnchor()
        self.positioning = make_positioning(config.positioning, config, Context(self.frame, self.anchor, self.events))
        if self.positioning.deferred and spill_dir is None:
            raise InputError("spill_dir", None, f"positioning {config.positioning!r} keeps the frames until the end: give the loop a folder")
        spill = Path(spill_dir) / "frames.spill" if self.positioning.deferred else None
        self.assembler = ModelAssembler(target_density=config.density, voxel_size=config.voxel_size, spill=spill, region=_model_region(config))
        self._assembly = ThreadPoolExecutor(1, thread_name_prefix="aerotraj-model")  # one thread: the calls run in order
        self._assembly_room = threading.Semaphore(ASSEMBLY_QUEUE)
        self._assembly_error: BaseException | None = None
        self.slam_session = -1
        self.drifted_from: float | None = None  # the model drops this session's frames from here on
        self.detector = None
        self.revisit = None  # the SLAM-side trigger of this session
        self._last_check = (None, 0.0)  # the detector's latest report (handled once) and its worst RMSE
        self._last_fix_t = -np.inf
        self._fixes: list[tuple[float, ...]] = []  # each valid GPS fix once, as aerotraj.slam.placement.FIX_COLUMNS
        self._take_off_sigmas: tuple[float, float] | None = None  # the take-off heading's (rad) and pad's (m) 1-sigma; None: given, not measured
        self._last_t, self._last_seq = -np.inf, -1
        self._mount = np.eye(4)

    # ---- input checks ----------------------------------------------------------------------
    def _skip(self, reason: str, frame: Frame, event: bool = True) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1
        if event:
            log.warning("frame %s at t=%s: %s; skipped", frame.seq, frame.t, reason)
            self.events.append({"t": float(frame.t) if np.isfinite(frame.t) else None, "event": "frame_skipped", "seq": int(frame.seq), "reason": reason})

    def _clean(self, frame: Frame) -> None:
        """Drop non-finite points (every per-point array in step), IMU rows and a bad mount."""
        # A whole-array sum is non-finite if any value is (or it overflows): the per-point mask,
        # 25x slower, only then.
        extra = [a for a in (frame.intensity, frame.point_time) if a is not None]
        if np.isfinite(frame.points.sum()) and all(np.isfinite(np.sum(a)) for a in extra):
            finite = None
        else:
            finite = np.isfinite(frame.points).all(axis=1)
            for a in extra:
                finite &= np.isfinite(a)
        if finite is not None and not finite.all():
            self.skipped["nonfinite_points"] = self.skipped.get("nonfinite_points", 0) + int((~finite).sum())
            log.info("frame %s: %d non-finite points dropped", frame.seq, int((~finite).sum()))
            frame.subset(finite)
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

    # ---- sessions --------------------------------------------------------------------------
    def _start_session(self, index: int, frame: Frame, start_pose: np.ndarray | None) -> None:
        """Session 0 starts at the take-off pose; a later one, after a return to the origin, at
        the pose found by registering its first scan against the origin map."""
        from aerotraj.slam.drift import DriftDetector
        from aerotraj.slam.recalibration import session_start_pose
        from aerotraj.slam.revisit import RevisitMonitor

        if not self.anchor.known:
            # The take-off pose defines the map frame.
            start = start_pose if start_pose is not None else session_start_pose(frame, self.frame)
            if start_pose is None:
                self._take_off_sigmas = (frame.take_off.yaw_sigma, frame.take_off.position_sigma) if frame.take_off is not None else (math.pi, 1e3)
            self.anchor.set(start, frame.mount)
            self.positioning.start_session(index, frame, start, anchored=True)
        else:
            start, found = self.anchor.relocalize(frame.points, frame.mount)
            self.positioning.start_session(index, frame, start, anchored=found)
            shift = np.linalg.norm(start[:3, 3] - self.anchor.pose[:3, 3])
            self.events.append({"t": frame.t, "event": "session_start", "session": index, "relocalized": found,
                                "relocalized_shift_m": float(shift)})
        self.slam_session, self.drifted_from = index, None
        self.detector = DriftDetector(self.config.drift, self.frame) if self.config.detect_drift else None
        self.revisit = RevisitMonitor(self.config.revisit) if self.config.revisit.enabled else None

    # ---- the frame step --------------------------------------------------------------------
    def step(self, frame: Frame, index: int = 0, start_pose: np.ndarray | None = None) -> tuple[dict, np.ndarray | None]:
        """One decoded frame of SLAM session `index`; returns (result for the drone, pose used or None).

        `start_pose`: evaluation only (the sweep, the baselines), where the first session starts
        instead of the frame's take-off state, so that the odometry alone is measured."""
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
            self._start_session(index, frame, start_pose)
        pose = self.positioning.pose(frame)
        if pose is None:
            self._skip("no_gps_fix", frame, event=False)
            out["skipped"] = "no_gps_fix"
            return out, None
        if index == 0 and not self.anchor.map.complete:
            self.anchor.map.add(frame.points, pose)
        self.poses.append((t, index, pose))
        if self.drifted_from is None and len(frame.points) and frame.seq % self.config.model_every == 0:
            self._keep(frame, pose, index, t)
        fixes = self._new_fixes(frame)
        if self.detector is not None:
            out.update(self._check_drift(frame, pose, fixes))
        if self.revisit is not None and len(frame.points):
            out.update(self._check_revisit(frame, pose))
        return out, pose

    def _new_fixes(self, frame: Frame) -> list:
        """The frame's GPS fix when it is one not seen before (a fix repeats until the next one)."""
        g = frame.gps
        if g is None or not g.t > self._last_fix_t:
            return []
        self._last_fix_t = g.t
        if g.valid:
            self._fixes.append(fix_row(g, self.frame.to_enu(g.lat, g.lon, g.alt)[0]))
        return [g]

    def _keep(self, frame: Frame, pose: np.ndarray, index: int, t: float) -> None:
        near = np.einsum("ij,ij->i", frame.points, frame.points) <= self.config.model_max_range**2
        intensity = None if frame.intensity is None else frame.intensity[near]
        self._assemble(self.assembler.add, frame.points[near], pose.copy(), index, t, intensity, len(self.poses) - 1)

    def _assemble(self, call, *args) -> None:
        """`call(*args)` on the model's thread, after every call queued before it."""
        self._assembly_room.acquire()
        self._assembly.submit(call, *args).add_done_callback(self._assembled)

    def _assembled(self, done: Future) -> None:
        self._assembly_room.release()
        if done.exception() is not None and self._assembly_error is None:
            self._assembly_error = done.exception()

    def _check_drift(self, frame: Frame, pose: np.ndarray, fixes: list) -> dict:
        from aerotraj.slam.recalibration import drift_onset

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
        if onset is None or self.drifted_from is not None or not self.positioning.drift_recalibrates:
            return {"drift": {"max_segment_rmse": worst}}
        return self._excessive(frame, onset, {"drift": {"max_segment_rmse": worst, "excessive": True}}, report.reason, trigger="gps")

    def _check_revisit(self, frame: Frame, pose: np.ndarray) -> dict:
        """The SLAM-side trigger (aerotraj.slam.revisit): the scan against the walls mapped a while ago."""
        check = self.revisit.update(frame.t, frame.points, pose)
        if check is None:
            return {}
        result = {"revisit": {"residual_m": check.residual_m, "residual_rad": check.residual_rad}}
        if not check.excessive or self.drifted_from is not None or not self.positioning.drift_recalibrates:
            return result
        result["revisit"]["excessive"] = True
        return self._excessive(frame, check.onset_t, result, f"revisit residual {check.residual_m:.2f} m / {check.residual_rad or 0.0:.4f} rad",
                               trigger="revisit", residual_m=check.residual_m)

    def _excessive(self, frame: Frame, onset: float, result: dict, reason: str, **event) -> dict:
        """Either trigger: drop the session's frames from `onset` on and call the drone back."""
        self.drifted_from = onset
        self._assemble(self.assembler.drop_session_after, self.slam_session, onset)
        dropped = sum(1 for ft, s, _ in self.poses if s == self.slam_session and ft > onset)
        self.events.append({"t": frame.t, "event": "excessive_drift", "session": self.slam_session, "onset_t": onset, "rmse": self._last_check[1],
                            "frames_dropped": dropped, **event})
        if self.config.recalibrate:
            result["command"] = {"cmd": "return_to_origin", "reason": reason, "last_good_t": onset}
        return result

    # ---- the end ---------------------------------------------------------------------------
    def finish(self) -> LoopResult:
        """The backend's final poses, moved by the GPS track's placement correction; a deferred
        backend's kept frames placed by them, an online model moved with them."""
        from dataclasses import replace

        from aerotraj.model.interior import drop_interior

        t0 = time.monotonic()
        self._assembly.shutdown(wait=True)
        if self._assembly_error is not None:
            raise self._assembly_error
        t1 = time.monotonic()
        extra, placement = {}, None
        if self.poses or self.positioning.deferred:
            t = np.array([p[0] for p in self.poses])
            sessions = np.array([p[1] for p in self.poses], dtype=int)
            online = np.array([p[2] for p in self.poses]).reshape(-1, 4, 4)
            final, extra = self.positioning.finish(t, sessions, online)
            placement = self._placement(t, final, sessions)
            if placement is not None:
                final = placement.poses(final)
                extra = {**extra, "placement": placement.to_dict()}
            self.poses = [(float(a), int(b), P) for a, b, P in zip(t, sessions, final)]
        t2 = time.monotonic()
        if self.assembler.spilled:
            self.assembler.repose([p for _, _, p in self.poses])
            self.assembler.settle()
            placement = None  # placed at the corrected poses already
        model = self.assembler.model()
        if placement is not None and len(model):
            model = replace(model, xyz=placement.points(model.xyz))
        model, interior = drop_interior(model, self.config.interior)
        # Wall clock, for the report (no decision reads it): the model's thread catching up, the
        # final poses (refinement, placement), the model placed at them.
        extra["loop_s"] = {"assembly_wait": round(t1 - t0, 2), "poses": round(t2 - t1, 2), "model": round(time.monotonic() - t2, 2)}
        return LoopResult(model, self.poses, {**self.positioning.summary(), **extra, "interior_points_dropped": interior,
                                              "points_outside_region": self.assembler.stats.points_outside})

    def _placement(self, t: np.ndarray, poses: np.ndarray, sessions: np.ndarray):
        """The placement correction from the GPS fixes (aerotraj.slam.placement), when asked for and
        the take-off state was measured (not given by the evaluator); with the registration of the
        session's keyframes onto the recon's placed map fused in where the settings name one and it
        passes its acceptance test (aerotraj.slam.map_placement). The track and the fixes after a
        drift onset, to the end of that session, stay out: the drifted track would turn the fit
        (the model drops those frames too)."""
        from dataclasses import replace

        from aerotraj.slam.map_placement import measure
        from aerotraj.slam.placement import Priors, refine_placement

        if not (self.config.gps_heading and self.positioning.gps_heading and self._take_off_sigmas is not None and self._fixes):
            return None
        heading, pad = self._take_off_sigmas
        priors = Priors(heading, math.radians(self.config.take_off_tilt_sigma_deg), pad)
        fixes = np.array(self._fixes)
        kept, kept_fixes = self._undrifted(t, sessions), self._undrifted(fixes[:, 0], sessions, t)
        if kept.sum() < 2:
            return None

        def fit(measurement=None):
            return refine_placement(t[kept], poses[kept, :3, 3], fixes[kept_fixes], self.anchor.pose[:3, 3], priors,
                                    tau=self.config.gps_bias_tau_s, velocity_tau=self.config.gps_velocity_tau_s, measurement=measurement)

        placement, recon = fit(), self._recon_map()
        if placement is None or recon is None:
            return placement
        m = measure(self._keyframe_cloud(t, poses), placement, recon, self.config.map_placement)
        return replace(fit((m.rotation, m.translation, m.covariance)) if m.applied else placement, map=m.summary())

    def _undrifted(self, times: np.ndarray, sessions: np.ndarray, frame_t: np.ndarray | None = None) -> np.ndarray:
        """Which of `times` lie outside every drifted span: from a drift event's onset to the last
        frame of its session (`frame_t`, the frames' times, where `times` are not those frames')."""
        frame_t = times if frame_t is None else frame_t
        keep = np.ones(len(times), bool)
        for e in self.events:
            if e["event"] == "excessive_drift" and (sessions == e["session"]).any():
                keep &= ~((times > e["onset_t"]) & (times <= frame_t[sessions == e["session"]].max()))
        return keep

    def _recon_map(self):
        """The recon session's placed map the settings name (aerotraj.slam.map_placement), or None."""
        from aerotraj.slam.map_placement import RECON_MAP_FILE, ReconMap

        if self.config.recon_map is None or not self.config.map_placement.enabled or self.dir is None:
            return None
        path = self.dir.parent / self.config.recon_map / RECON_MAP_FILE
        if not path.is_file():
            log.warning("recon map %s not found: the placement from the GPS track alone", path)
            self.events.append({"t": self._last_t, "event": "recon_map_missing", "session": self.config.recon_map})
            return None
        return ReconMap.load(path)

    def _keyframe_cloud(self, t: np.ndarray, poses: np.ndarray) -> np.ndarray:
        """The odometry's keyframe clouds of its last session at their final poses (before the
        placement), those after a drift onset left out (the model drops their frames)."""
        from aerotraj.slam.session_align import world_cloud

        keyframes = getattr(getattr(self.positioning, "odometry", None), "keyframes", None) or []
        k = np.searchsorted(t, [f.t for f in keyframes]).clip(0, max(len(t) - 1, 0))
        keep = [i for i, f in enumerate(keyframes) if len(t) and t[k[i]] == f.t and (self.drifted_from is None or f.t <= self.drifted_from)]
        return world_cloud([keyframes[i].points for i in keep], poses[k[keep]]) if keep else np.zeros((0, 3))
