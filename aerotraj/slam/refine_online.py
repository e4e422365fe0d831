"""Session refinement during the flight: aerotraj.slam.refine's keyframe pose graph kept up to date
as the keyframes arrive, so that a session's end only does what is left.

Each keyframe the odometry inserts is one pass of its session's `SessionRefiner`:

* its node joins an incremental pose graph (gtsam iSAM2) with its odometry edge, at the estimate of
  the keyframe before it moved by the odometry's step;
* it is registered against the submaps of its loop targets, chosen (`loop_targets`) and started
  from the current estimate; a submap is built in its centre keyframe's frame, so it stays valid
  while the graph moves it, and is rebuilt once its keyframes moved relative to each other;
* a target already tied to it is skipped (`loop_tie`): one within `submap_keyframes` of a loop edge
  of the keyframe just before it, whose odometry edges carry that loop (about half the
  registrations, the same model: docs/measurements.md, "Model ready within seconds");
* every earlier keyframe that has moved relative to one of its targets by more than
  `reregister_shift` (RMS over its points) since the pose that registration started from is
  registered again from the current estimate: the offline passes' re-registration from optimised
  poses, where the start has changed enough to change the result (a registration started where the
  last one started gives what it gave); each keyframe is registered at most `iterations` times.

A session's end (`finish`) registers again what is still stale and runs Levenberg-Marquardt over the
whole graph from the iSAM2 estimate: the last relinearisation.

`OnlineRefinement` runs the passes of every session in order in one worker process. Passes are
triggered by keyframes only, each reads only what the keyframes handed over and the passes before
it left, and `finish` waits for all of them: the result is the same however fast the worker runs
(no decision reads a clock); the frame path queues keyframes, and waits only while the worker is
more than `max_backlog` passes behind, the worker at the frames' priority meanwhile; once the last
frame is in, it runs at its caller's priority (`finish`), the frames needing none. A process, not a thread:
small_gicp's registration and gtsam's iSAM2 update release the GIL, but the covariances, the
submaps' voxel insertion and Levenberg-Marquardt hold it, tens of ms per keyframe that a frame
would wait for; and a process can run at a lower priority, so that on a machine with no core to
spare the frames go first. Measurements: docs/measurements.md, "Session refinement".
"""

from __future__ import annotations

import collections
import os
import pickle
import queue
import subprocess
import sys
import threading
import time
import traceback
import weakref

import numpy as np
from scipy.spatial.transform import Rotation

from aerotraj.errors import require
from aerotraj.slam.refine import (Keyframe, RefineConfig, RefineResult, covariance_cloud, loop_edge, loop_factor, loop_targets,
                                  odometry_factor, prior_factor, solve, submap)
from aerotraj.slam.session_align import SessionAlignConfig, SessionAligner, SessionAlignment, undrifted


WORKER_NICE = 10  # the worker takes the CPU that the frame paths leave: a busy machine slows its passes, not the frames


class _Lru(collections.OrderedDict):
    """A bounded cache; which entries it holds changes the time, never the result."""

    def __init__(self, size: int):
        super().__init__()
        self.size = size

    def get_or(self, key, make):
        if key in self:
            self.move_to_end(key)
            return self[key]
        value = self[key] = make()
        if len(self) > self.size:
            self.popitem(last=False)
        return value


def _rms_shift(delta: np.ndarray, mean: np.ndarray, second: np.ndarray) -> np.ndarray:
    """RMS displacement of a cloud's points (first and second moments `mean`, `second`) under the
    small motions `delta` (m, 4, 4), each in the cloud's frame."""
    w = Rotation.from_matrix(delta[:, :3, :3]).as_rotvec()
    v = delta[:, :3, 3]
    rot = np.einsum("mi,mij,mj->m", w, np.trace(second, axis1=-2, axis2=-1)[:, None, None] * np.eye(3) - second, w)
    return np.sqrt(np.maximum(np.einsum("mi,mi->m", v, v) + 2 * np.einsum("mi,mi->m", v, np.cross(w, mean)) + rot, 0.0))


class SessionRefiner:
    """One session's incremental pose graph; `add` each keyframe in order, then `finish`."""

    def __init__(self, config: RefineConfig):
        import gtsam

        self.config = config
        self.keyframes: list[Keyframe] = []
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(0.01)
        params.relinearizeSkip = 1
        self._isam = gtsam.ISAM2(params)
        self._chain: list = []  # prior and odometry edges, for the final solve
        self._X = np.zeros((0, 4, 4))  # the current estimate
        self._moments: list[tuple[np.ndarray, np.ndarray]] = []  # each keyframe's point mean and second moment
        # Per keyframe: its registrations' (target, start pose target <- keyframe), its loop
        # factors with their iSAM2 indices, how often it was registered.
        self._refs: dict[int, list[tuple[int, np.ndarray]]] = {}
        self._loops: dict[int, list] = {}
        self._loop_ids: dict[int, list[int]] = {}
        self._edges: dict[int, list[int]] = {}  # per keyframe: the targets of its loop edges
        self._tries: dict[int, int] = {}
        # Clouds: twice what one pass's targets' submaps hold (`loop_candidates` of 2 `submap_keyframes` + 1
        # keyframes; each about 1 MB): fewer thrash on a tour that comes back, every submap built from
        # clouds computed again. Submaps: what the next keyframes' targets need (each a few MB).
        self._clouds = _Lru(2 * (2 * config.submap_keyframes + 1) * config.loop_candidates)
        self._submaps = _Lru(6 * config.loop_candidates)
        self._submap_poses: dict[int, tuple[tuple[int, ...], np.ndarray]] = {}  # target -> its keyframes and their poses in its frame
        self.registrations = 0
        self.seconds = 0.0

    # ---- a pass ------------------------------------------------------------------------------
    def add(self, keyframe: Keyframe) -> None:
        """One keyframe's pass: its node and loops, and the re-registration of what went stale."""
        import gtsam

        t0 = time.perf_counter()
        i = len(self.keyframes)
        if i:
            require(keyframe.t > self.keyframes[-1].t, "keyframe", keyframe.t, f"after the last keyframe's {self.keyframes[-1].t:.3f} s")
        pose = np.asarray(keyframe.pose, float)
        p = np.asarray(keyframe.points, float)
        self.keyframes.append(keyframe)
        self._moments.append((p.sum(axis=0) / max(len(p), 1), p.T @ p / max(len(p), 1)))
        values = gtsam.Values()
        if i == 0:
            factors = [prior_factor(pose)]
            self._X = pose[None].copy()
        else:
            step = np.linalg.inv(self.keyframes[i - 1].pose) @ pose
            factors = [odometry_factor(i - 1, step, self.config)]
            self._X = np.concatenate([self._X, (self._X[i - 1] @ step)[None]])
        self._chain += factors
        values.insert(i, gtsam.Pose3(self._X[i]))
        stale = self._stale()
        loops, removed = self._register([*stale, i])
        self._update(factors, values, loops, removed)
        self.seconds += time.perf_counter() - t0

    def finish(self) -> RefineResult:
        """Register again what is still stale, then solve the whole graph from the iSAM2 estimate."""
        t0 = time.perf_counter()
        if not self.keyframes:
            return RefineResult(np.zeros((0, 4, 4)), 0, 0, 0.0, 0.0)
        for _ in range(self.config.iterations):
            stale = self._stale()
            if not stale:
                break
            loops, removed = self._register(stale)
            self._update([], None, loops, removed)
        factors = self._chain + [f for fs in self._loops.values() for f in fs]
        poses = solve(factors, self._X) if len(self.keyframes) > 1 else self._X.copy()
        end = time.perf_counter() - t0
        self.seconds += end
        return RefineResult(poses, sum(len(f) for f in self._loops.values()), self.registrations, self.seconds, end)

    # ---- pieces ------------------------------------------------------------------------------
    def _update(self, factors: list, values, loops: list, removed: list[int]) -> None:
        import gtsam

        graph = gtsam.NonlinearFactorGraph()
        for f in factors:
            graph.add(f)
        for _, f in loops:
            graph.add(f)
        result = self._isam.update(graph, values if values is not None else gtsam.Values(), removed)
        ids = result.getNewFactorsIndices()[len(factors):]
        for (i, f), fid in zip(loops, ids):
            self._loops[i].append(f)
            self._loop_ids[i].append(fid)
        rows = gtsam.utilities.extractPose3(self._isam.calculateEstimate())  # per key: rotation row by row, translation
        X = np.tile(np.eye(4), (len(rows), 1, 1))
        X[:, :3, :3], X[:, :3, 3] = rows[:, :9].reshape(-1, 3, 3), rows[:, 9:]
        self._X = X

    def _stale(self) -> list[int]:
        """Keyframes (with registrations left) that moved relative to a target by more than
        `reregister_shift` since the pose that registration started from."""
        rows = [(i, j, ref) for i, refs in self._refs.items() if self._tries[i] < self.config.iterations for j, ref in refs]
        if not rows:
            return []
        i = np.array([r[0] for r in rows])
        j = np.array([r[1] for r in rows])
        now = np.einsum("nij,njk->nik", np.linalg.inv(self._X[j]), self._X[i])
        delta = np.einsum("nij,njk->nik", np.linalg.inv(np.array([r[2] for r in rows])), now)
        return sorted(set(i[self._shift(delta, i) > self.config.reregister_shift].tolist()))

    def _register(self, keyframes: list[int]) -> tuple[list, list[int]]:
        """Register `keyframes` against their targets from the current estimate: the new loop
        factors (keyframe, factor) and the iSAM2 indices of the ones they replace."""
        times = np.array([k.t for k in self.keyframes])
        loops, removed = [], []
        for i in keyframes:
            removed += self._loop_ids.get(i, [])
            self._loops[i], self._loop_ids[i], self._refs[i], self._edges[i] = [], [], [], []
            self._tries[i] = self._tries.get(i, 0) + 1
            for j in self._untied(loop_targets(times, self._X[:, :3, 3], i, self.config), i):
                init = np.linalg.inv(self._X[j]) @ self._X[i]
                self.registrations += 1
                edge = loop_edge(self._submap(j), self._cloud(i), init, self.config)
                self._refs[i].append((j, init))
                if edge is not None:
                    loops.append((i, loop_factor(j, i, *edge, self.config)))
                    self._edges[i].append(j)
        return loops, removed

    def _untied(self, targets: list[int], i: int) -> list[int]:
        """`targets` less those already tied to keyframe `i`: within `submap_keyframes` of a loop edge
        that one of the `loop_tie` keyframes before it has. Those share most of the target's submap,
        and the odometry edges between them carry that loop to `i`: registering it again adds little."""
        tied = [t for k in range(max(0, i - self.config.loop_tie), i) for t in self._edges.get(k, ())]
        return [j for j in targets if all(abs(j - t) > self.config.submap_keyframes for t in tied)]

    def _cloud(self, k: int):
        return self._clouds.get_or(k, lambda: covariance_cloud(self.keyframes[k].points, self.config))

    def _submap(self, j: int):
        """Keyframe `j`'s submap in its frame, at the relative poses it was last built with while
        its keyframes have not moved relative to it by more than `reregister_shift` (kept apart
        from the map itself, so that the cache's size never changes a result)."""
        s = self.config.submap_keyframes
        members = tuple(range(max(0, j - s), min(len(self.keyframes), j + s + 1)))
        rel = np.einsum("ij,njk->nik", np.linalg.inv(self._X[j]), self._X[list(members)])
        kept = self._submap_poses.get(j)
        moved = kept is None or kept[0] != members
        if not moved:
            moved = self._shift(np.einsum("nij,njk->nik", np.linalg.inv(kept[1]), rel), members).max() > self.config.reregister_shift
        if moved:
            kept = self._submap_poses[j] = (members, rel)
            self._submaps.pop(j, None)
        return self._submaps.get_or(j, lambda: submap([self._cloud(m) for m in kept[0]], kept[1], self.config))

    def _shift(self, delta: np.ndarray, keyframes) -> np.ndarray:
        """RMS displacement of each keyframe's points under its small motion `delta` (its own frame)."""
        return _rms_shift(delta, np.array([self._moments[k][0] for k in keyframes]), np.array([self._moments[k][1] for k in keyframes]))


class OnlineRefinement:
    """Every session's `SessionRefiner`, run in order in a worker process (`serve`).

    The frame path queues each keyframe; a thread here writes the queue to the worker's pipe and
    another counts the passes the worker has run. A frame waits only while the worker has more than
    `max_backlog` passes left (backpressure, counted in passes, never timed), so that the session's
    end finds at most that many: on a machine with no core to spare the flight slows down instead
    of the model's wait growing. `worker`: the command that starts it (tests start one slowed down)."""

    def __init__(self, config: RefineConfig, align: SessionAlignConfig | None = None, worker: list[str] | None = None):
        self.config = config
        self.align = align
        self.alignments: list[SessionAlignment] = []  # after `finish`, with `align`: each later session's
        self.align_seconds = 0.0  # the worker's time aligning the sessions `finish` ended (a figure)
        self.worker = worker or [sys.executable, "-m", "aerotraj.slam.refine_online"]
        self._keyframes: dict[int, list[Keyframe]] = {}
        self._ended: set[int] = set()
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._process: subprocess.Popen | None = None
        self._replies = _Replies()
        self._sent = 0  # keyframes handed over

    def add(self, session: int, keyframe: Keyframe) -> None:
        """Queue keyframe's pass (the worker starts at the first one)."""
        require(session not in self._ended, "session", session, "still open (its end is queued)")
        if self._process is None:
            self._start()
        self._keyframes.setdefault(session, []).append(keyframe)
        self._queue.put(("add", session, keyframe))
        self._sent += 1
        if self.config.max_backlog and self._sent - self._replies.done > self.config.max_backlog:
            # The frames wait for the worker: while they do it runs at their priority (where the system
            # allows it), or any other busy process on the machine would hold both back.
            mine = os.getpriority(os.PRIO_PROCESS, 0)
            _renice(self._process.pid, mine)
            self._replies.wait(lambda r: self._sent - r.done <= self.config.max_backlog)
            _renice(self._process.pid, min(mine + WORKER_NICE, 19))

    def end_session(self, session: int, onset: float | None = None) -> None:
        """Queue the session's end, behind its passes (a session ends when the next one starts);
        `onset`: its drift onset, where it had one (its keyframes after it stay out of the alignment)."""
        if session in self._keyframes and session not in self._ended:
            self._ended.add(session)
            self._queue.put(("end", session, onset))

    def finish(self, onsets: dict[int, float] | None = None) -> dict[int, RefineResult]:
        """Every session's result, once the worker ran all that was queued (and, with `align`, the
        sessions aligned: `alignments`); its error is raised here. `onsets`: the drift onsets of the
        sessions not ended yet."""
        if self._process is None:
            return {}
        self._queue.put(("finish", onsets or {}))
        _renice(self._process.pid, os.getpriority(os.PRIO_PROCESS, 0))
        self._queue.put(None)
        status, payload = self._replies.wait(lambda r: False)
        if status == "eof":
            status, payload = "error", f"the refinement worker exited with code {self._process.wait()}"
        self._process.wait()
        if status != "ok":
            raise RuntimeError(f"online refinement failed: {payload}")
        results, self.alignments, self.align_seconds = payload
        return results

    def keyframes(self, session: int) -> list[Keyframe]:
        return self._keyframes.get(session, [])

    def _start(self) -> None:
        self._process = subprocess.Popen(self.worker, stdin=subprocess.PIPE, stdout=subprocess.PIPE)
        threading.Thread(target=_write, args=(self._queue, self._process.stdin), daemon=True, name="aerotraj-refine-pipe").start()
        threading.Thread(target=self._replies.read, args=(self._process.stdout,), daemon=True, name="aerotraj-refine-replies").start()
        weakref.finalize(self, self._queue.put, None)  # dropped unfinished: the worker reads the end of its input and exits
        self._queue.put(("config", self.config.model_dump(), None if self.align is None else self.align.model_dump()))


class _Replies:
    """What the worker sends back: a "done" after each keyframe's pass (counted), then its result
    ("ok" or "error"), or the end of the pipe ("eof")."""

    def __init__(self):
        self._cond = threading.Condition()
        self.done = 0
        self.final: tuple | None = None

    def read(self, pipe) -> None:
        while True:
            try:
                msg = pickle.load(pipe)
            except (EOFError, pickle.UnpicklingError, OSError):
                msg = ("eof", None)
            with self._cond:
                if msg[0] == "done":
                    self.done += 1
                else:
                    self.final = msg
                self._cond.notify_all()
            if msg[0] != "done":
                return

    def wait(self, ready) -> tuple | None:
        """Until `ready(self)` or the worker's result (or end) came; that result, if it did."""
        with self._cond:
            self._cond.wait_for(lambda: ready(self) or self.final is not None)
            return self.final


def _renice(pid: int, nice: int) -> None:
    """The worker at `nice` where the system allows it (root, or a nice limit that does): once the
    last frame is in, what it has left is all that the model waits for, and no frame needs the CPU."""
    try:
        os.setpriority(os.PRIO_PROCESS, pid, nice)
    except (PermissionError, ProcessLookupError):  # no right to raise a priority / already gone
        pass


def _write(messages: queue.SimpleQueue, pipe) -> None:
    """The queued messages to the worker's pipe until None; then its end."""
    try:
        while (msg := messages.get()) is not None:
            pickle.dump(msg, pipe, protocol=pickle.HIGHEST_PROTOCOL)
            pipe.flush()
    except (BrokenPipeError, OSError):  # the worker died: finish reports it
        pass
    finally:
        try:
            pipe.close()
        except OSError:
            pass


def serve(messages=None, results=None) -> None:
    """The worker: messages from `OnlineRefinement` in order ("config", "add", "end", "finish"); a
    "done" back after each pass, the results (or the error) when it is told to finish; it ends at the end of its input
    (the frame loop was dropped unfinished, or its process died). With an alignment config, each
    session is aligned onto the earlier ones as it ends and the next one's target is prepared while
    it flies (aerotraj.slam.session_align)."""
    process = messages is None
    if process:
        messages = sys.stdin.buffer
        results = os.fdopen(os.dup(1), "wb")
        os.dup2(2, 1)  # anything a library prints goes to stderr, not into the results
        os.nice(WORKER_NICE)
    refiners: dict[int, SessionRefiner] = {}
    done: dict[int, RefineResult] = {}
    alignments: list[SessionAlignment] = []
    config, aligner = RefineConfig(), None

    def end(session: int, onset: float | None) -> float:
        """The session's refinement finished and, with an aligner, the session aligned: the alignment's seconds."""
        refiner = refiners.pop(session)  # its caches (a few hundred MB) go back during the flight
        done[session] = refiner.finish()
        if aligner is None:
            return 0.0
        t0 = time.perf_counter()
        alignment = aligner.add(session, *undrifted(refiner.keyframes, done[session].poses, onset))
        alignments.extend([alignment] if alignment is not None else [])
        return time.perf_counter() - t0

    while True:
        try:
            msg = pickle.load(messages)
        except (EOFError, pickle.UnpicklingError):  # the end, or a message cut off by its writer's end
            return
        try:
            if msg[0] == "config":
                config = RefineConfig.model_validate(msg[1])
                aligner = None if msg[2] is None else SessionAligner(SessionAlignConfig.model_validate(msg[2]))
            elif msg[0] == "add":
                refiners.setdefault(msg[1], SessionRefiner(config)).add(msg[2])
                _reply(results, ("done",))
            elif msg[0] == "end":
                end(msg[1], msg[2])
                if aligner is not None:
                    aligner.prepare()  # the next session's target, while it flies
            elif msg[0] == "finish":
                seconds = sum(end(session, msg[1].get(session)) for session in list(refiners))
                _reply(results, ("ok", (done, alignments, round(seconds, 2))))
                if process:
                    os._exit(0)  # the results are sent: the caches' teardown (tenths of a second) would only delay the caller's wait
                return
        except Exception:
            _reply(results, ("error", traceback.format_exc()))
            return


def _reply(results, message) -> None:
    try:
        pickle.dump(message, results, protocol=pickle.HIGHEST_PROTOCOL)
        results.flush()
    except BrokenPipeError:  # nobody is waiting any more
        pass


if __name__ == "__main__":
    serve()
