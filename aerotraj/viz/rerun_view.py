"""A live (or recorded) 3D view of a mission in Rerun: frames, poses, GPS, the growing model, drift.

Library: `rerun-sdk` (`import rerun`). One `RecordingStream` per view (not the global one, so
several views and tests do not share state), sent to a spawned viewer, a gRPC server a viewer
connects to, an `.rrd` file, or several at once (`set_sinks`).

Entities (world = the mission's ENU frame, z up):

====================  ==================================================================
world/drone           Transform3D: world <- sensor pose of the latest frame
world/drone/lidar     Points3D: that frame's points in the sensor frame, coloured by
                      intensity (or height)
world/trajectory      LineStrips3D: the poses flown so far
world/gps             Points3D: the latest fix in ENU; world/gps_track the fixes so far
world/model           Points3D: the assembled model (at most `max_points`, evenly thinned)
world/plan            LineStrips3D + Points3D (static): the planned waypoints
drift/segment_rmse    Scalars: per-segment RMSE against GPS; drift/threshold beside it
====================  ==================================================================

Timelines: `time` (seconds; a timestamp for epoch-stamped real flights) and `frame` (sequence).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from aerotraj.errors import InputError

_EPOCH = 1e8  # stamps beyond ~3 years are wall-clock time (real bags), below it flight time


def _colours(values: np.ndarray) -> np.ndarray:
    """uint8 RGB from a scalar per point (5th..95th percentile stretched over a blue-to-yellow ramp)."""
    v = np.asarray(values, np.float64)
    if not len(v):
        return np.zeros((0, 3), np.uint8)
    lo, hi = np.percentile(v, [5, 95])
    s = np.clip((v - lo) / (hi - lo), 0, 1) if hi > lo else np.zeros_like(v)
    ramp = np.array([[68, 1, 84], [59, 82, 139], [33, 145, 140], [94, 201, 98], [253, 231, 37]], np.float64)
    x = s * (len(ramp) - 1)
    i = np.minimum(x.astype(int), len(ramp) - 2)
    f = (x - i)[:, None]
    return ((1 - f) * ramp[i] + f * ramp[i + 1]).astype(np.uint8)


class RerunView:
    """Log a mission to Rerun. Give at least one sink: `spawn` (a local viewer), `save_path`
    (an .rrd file) or `serve` (a gRPC server; its URL is `self.url`)."""

    def __init__(self, spawn: bool = False, save_path: str | Path | None = None, *, serve: bool = False,
                 application_id: str = "aerotraj", max_points: int = 500_000):
        import rerun as rr

        if not (spawn or save_path or serve):
            raise InputError("rerun", None, "give spawn=True, a save_path (.rrd) or serve=True")
        if max_points < 1:
            raise InputError("max_points", max_points, "must be >= 1")
        self.rr = rr
        self.rec = rr.RecordingStream(application_id)
        self.url: str | None = None
        self.max_points = max_points
        sinks = []
        if save_path is not None:
            save_path = Path(save_path)
            if not save_path.parent.is_dir():
                raise InputError("save_path", str(save_path), "its folder does not exist")
            sinks.append(rr.FileSink(str(save_path)))
        if spawn:
            self.rec.spawn(connect=False)
            sinks.append(rr.GrpcSink())
        if serve:
            if sinks:
                raise InputError("serve", True, "a served view cannot also spawn or save; use one")
            self.url = self.rec.serve_grpc()
        else:
            self.rec.set_sinks(*sinks)
        self.save_path = save_path
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.rec.log("drift/threshold", rr.SeriesLines(colors=[[220, 50, 50]], names=["threshold"]), static=True)
        self.rec.log("drift/segment_rmse", rr.SeriesLines(colors=[[40, 110, 220]], names=["segment RMSE (m)"]), static=True)
        self._path: list[np.ndarray] = []
        self._gps: list[np.ndarray] = []

    def _time(self, t: float, seq: int | None = None) -> None:
        if t > _EPOCH:
            self.rec.set_time("time", timestamp=float(t))
        else:
            self.rec.set_time("time", duration=float(t))
        if seq is not None:
            self.rec.set_time("frame", sequence=int(seq))

    def log_frame(self, frame, pose: np.ndarray | None = None) -> None:
        """One frame's points under the pose world <- sensor (default: the frame's true pose)."""
        rr = self.rr
        pose = frame.pose_true if pose is None else np.asarray(pose, np.float64)
        self._time(frame.t, frame.seq)
        if pose is not None:
            if pose.shape != (4, 4) or not np.isfinite(pose).all():
                raise InputError("pose", f"array{pose.shape}", "must be a finite 4x4 matrix")
            self.rec.log("world/drone", rr.Transform3D(translation=pose[:3, 3], mat3x3=pose[:3, :3]))
            self._path.append(pose[:3, 3].copy())
            if len(self._path) > 1:
                self.rec.log("world/trajectory", rr.LineStrips3D([np.array(self._path)], colors=[[230, 120, 20]]))
        shade = frame.intensity if frame.intensity is not None else frame.points[:, 2]
        self.rec.log("world/drone/lidar", rr.Points3D(frame.points, colors=_colours(shade), radii=0.03))

    def log_gps(self, fix_enu, t: float | None = None) -> None:
        """A GPS fix already in the mission's ENU frame (metres)."""
        p = np.asarray(fix_enu, np.float64).reshape(3)
        if t is not None:
            self._time(t)
        if not np.isfinite(p).all():
            return  # a fix without a solution has no place to be drawn
        self._gps.append(p)
        self.rec.log("world/gps", self.rr.Points3D([p], colors=[[40, 200, 60]], radii=0.3))
        if len(self._gps) > 1:
            self.rec.log("world/gps_track", self.rr.LineStrips3D([np.array(self._gps)], colors=[[40, 200, 60]]))

    def log_model(self, points, t: float | None = None) -> None:
        """The model so far (world frame), thinned evenly to `max_points`."""
        pts = np.asarray(points, np.float32).reshape(-1, 3)
        if len(pts) > self.max_points:
            pts = pts[np.linspace(0, len(pts) - 1, self.max_points).astype(np.int64)]
        if t is not None:
            self._time(t)
        self.rec.log("world/model", self.rr.Points3D(pts, colors=_colours(pts[:, 2]), radii=0.05))

    def log_drift(self, t: float, segment_rmse: float, threshold: float) -> None:
        """One drift check (paper, Algorithm 1): the segment's RMSE against GPS and the threshold."""
        self._time(t)
        self.rec.log("drift/segment_rmse", self.rr.Scalars(float(segment_rmse)))
        self.rec.log("drift/threshold", self.rr.Scalars(float(threshold)))

    def log_plan(self, waypoints) -> None:
        """The planned path (world frame), static: it does not change over the flight."""
        wp = np.asarray(waypoints, np.float64).reshape(-1, 3)
        self.rec.log("world/plan", self.rr.LineStrips3D([wp], colors=[[90, 90, 240]]), static=True)
        self.rec.log("world/plan/waypoints", self.rr.Points3D(wp, colors=[[90, 90, 240]], radii=0.4), static=True)

    def close(self) -> None:
        """Flush everything to the sinks (the .rrd file is complete after this)."""
        self.rec.flush()
        self.rec.disconnect()

    def __enter__(self) -> RerunView:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
