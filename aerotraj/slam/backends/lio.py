"""`slam`: aerotraj's LiDAR-inertial odometry, each session refined by its keyframe pose graph.

The refinement (aerotraj.slam.refine) registers each keyframe against the submaps of earlier ones
that saw the same walls and solves a keyframe pose graph; every frame then follows its keyframes'
correction. With `refine.online` (the default) the graph is built during the flight: each keyframe
is handed to a worker process as it enters the odometry's map (aerotraj.slam.refine_online), a
session's end is queued when the next one starts, and `finish` waits for what is queued and does
what is left; otherwise all of it runs in `finish`. Drift detection runs on the online poses, as
the drone needs them in flight: the worker's estimate could reach it deterministically only a fixed
number of keyframes late, with the frame waiting whenever the worker is further behind, and it
would change what calls the drone back (the revisit trigger measures what loops would correct).
Then each later session is aligned, as one rigid body, onto the earlier ones
(aerotraj.slam.session_align: a session started at the origin can start a few tenths of a degree
tilted and keep it); online, by the worker as each session ends, so that the flight's end aligns
only the last one. With `refine.enabled` off the online poses are final and the model grows as
frames arrive.
"""

from __future__ import annotations

import time

import numpy as np

from aerotraj.frame import Frame
from aerotraj.slam.backends.base import Context, OdometryPositioning, PositioningConfig


class LioPositioning(OdometryPositioning):
    name = "slam"

    def __init__(self, config: PositioningConfig, context: Context):
        super().__init__(config, context)
        self.refining = config.refine.enabled
        self._keyframes: dict[int, list] = {}  # session -> its odometry keyframes (refined at the end)
        self._online = None
        if self.refining and config.refine.online:
            from aerotraj.slam.refine_online import OnlineRefinement

            self._online = OnlineRefinement(config.refine, config.session_align if config.session_align.enabled else None)

    @property
    def deferred(self) -> bool:  # type: ignore[override]
        return self.refining

    def start_session(self, index: int, frame: Frame, start: np.ndarray, anchored: bool) -> None:
        if self._online is not None and self.session >= 0:
            self._online.end_session(self.session, self._onsets().get(self.session))
        self._keep_keyframes()
        super().start_session(index, frame, start, anchored)
        if self._online is not None:
            self.odometry.on_keyframe = lambda keyframe: self._online.add(self.session, keyframe)

    def _keep_keyframes(self) -> None:
        if self.refining and self._online is None and self.odometry is not None:
            self._keyframes[self.session] = self.odometry.keyframes

    def pose(self, frame: Frame) -> np.ndarray:
        return self._odometry_pose(frame)[0]

    def finish(self, t: np.ndarray, sessions: np.ndarray, poses: np.ndarray) -> tuple[np.ndarray, dict]:
        if not self.refining:
            return poses, {}
        from aerotraj.slam.refine import correct_poses, refine_keyframes
        from aerotraj.slam.session_align import align_sessions, undrifted

        extra, align = {}, self.config.session_align.enabled
        if self._online is not None:
            t0 = time.monotonic()
            results = self._online.finish(self._onsets())
            extra["refine_wait_s"] = round(time.monotonic() - t0, 2)  # the worker's backlog and the sessions' ends (a figure, wall clock)
            keyframes = {s: self._online.keyframes(s) for s in results}
            alignments, align_s = self._online.alignments, self._online.align_seconds
        else:
            self._keep_keyframes()
            keyframes = self._keyframes
            results = {s: refine_keyframes(k, self.config.refine) for s, k in keyframes.items()}
            t0, onsets, alignments = time.monotonic(), self._onsets(), []
            if align:
                kept = {s: undrifted(keyframes[s], r.poses, onsets.get(s)) for s, r in results.items()}
                alignments = align_sessions({s: c for s, (c, _) in kept.items()}, {s: p for s, (_, p) in kept.items()}, self.config.session_align)
            align_s = round(time.monotonic() - t0, 2)
        poses = poses.copy()
        done = []
        for session, result in results.items():
            mine = sessions == session
            before = np.array([k.pose for k in keyframes[session]]).reshape(-1, 4, 4)
            poses[mine] = correct_poses(t[mine], poses[mine], [k.t for k in keyframes[session]], before, result.poses)
            done.append({"session": session, "online": self._online is not None, **result.summary()})
        if align and len(results) > 1:
            for a in alignments:
                if a.applied:
                    mine = sessions == a.session
                    poses[mine] = np.einsum("ij,njk->nik", a.transform, poses[mine])
            extra["session_align"] = [a.summary() for a in alignments]
            extra["session_align_s"] = align_s  # a figure: the alignment left for the flight's end (online: the last session's)
        return poses, {"refine": done, **extra}

    def _onsets(self) -> dict[int, float]:
        """Each session's drift onset, where drift was detected (its keyframes after it stay out of the alignment)."""
        return {e["session"]: e["onset_t"] for e in self.context.events if e.get("event") == "excessive_drift"}
