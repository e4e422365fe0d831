"""Each building's evaluation for the report, in worker processes: its point model against the
truth (as placed and after the rigid fit), its mesh (written, then measured as the model is) and
its LOD2 parts.

A building's evaluation reads only its own cloud session's files, so it can start as soon as that
session has ended, while the drone flies on: `BuildingEvaluator(nice=EVAL_NICE)` takes the
buildings as the mission ends them (`submit`; not the last one, which no flight follows), one at a
time, behind the flight's processes (the cloud's refinement worker is at nice 10), on the CPU they
leave. Once the mission has ended, the report takes back what that one has not started (`claim`)
and evaluates it at the normal priority, on two workers beside the merged model's files; the one
still running is put back to the normal priority where the system lets a process do that
(`renice`: root, or a nice limit that allows it), else it stays at nice 19, which a busy machine
leaves next to nothing. Each figure comes from the same functions and none reads a clock: the
report is the same whichever worker evaluated a building, and when.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
from concurrent.futures import Future
from pathlib import Path
from types import SimpleNamespace

EVAL_NICE = 19  # during the mission: below the refinement worker's nice 10, the evaluation takes what the flight leaves
WORKERS = 2  # the buildings evaluated at once after the mission

_state: dict = {}  # a worker's scene and its truth samples


def _work(conn, scene, spacing: float, nice: int, args: tuple) -> None:
    """A worker process: one building's `evaluate_building`, its result (or error) sent on `conn`."""
    import traceback

    os.nice(nice)
    try:
        _state["scene"], _state["truth"] = scene, scene.truth_points(spacing)
        conn.send(("ok", evaluate_building(*args)))
    except BaseException:
        conn.send(("error", traceback.format_exc()))


def evaluate_building(result, found, config, frame, out: Path) -> dict:
    """One building's figures: the `truth` it matches, `quality` and `shape` (report.quality / shape_quality), `crop` (for
    the report's pictures), its `mesh` entry (mesh files written into out/meshes) and `lod2`
    (report_lod2.lod2_building). `result`: its BuildingResult; `found`: the building it was planned on."""
    from aerotraj import report
    from aerotraj.report_lod2 import lod2_building
    from aerotraj.report_mesh import mesh_row

    scene, truth_all = _state["scene"], _state["truth"]
    truth = report.truth_match(scene, found)
    model = report.model_points(result.summary)
    crop = report.crop_to_building(scene, truth, model, truth_all)
    quality, shape = report.quality(crop), report.shape_quality(scene, truth, model, truth_all)
    row = {"truth": truth, **quality, **shape}
    one = SimpleNamespace(results=[result], buildings=[found], config=config, frame=frame)
    mesh = mesh_row(one, [row], out, report.as_model(scene, truth_all))["buildings"][0]
    return {"truth": truth, "quality": quality, "shape": shape, "crop": crop, "mesh": mesh, "lod2": lod2_building(found, row, model, scene, config.recon)}


class BuildingEvaluator:
    """`evaluate_building` of a mission's buildings, each in its own process at `nice`, at most
    `workers` at once; `with` it, `submit` buildings, then `result` each (submitted then if it was
    not). A building waits here until a worker is free, so that `claim` can still take it back; the
    workers are stopped at the end, whatever they were doing."""

    def __init__(self, scene, config, out: Path, truth_spacing: float, workers: int = WORKERS, nice: int = 0):
        self.scene, self.config, self.out, self.workers = scene, config, Path(out), workers
        self._spacing, self._nice = truth_spacing, nice
        self._futures: dict[int, Future] = {}  # each building's, once a worker has it
        self._waiting: dict[int, tuple] = {}  # submitted, no worker free yet: index -> its arguments
        self._processes: list = []
        self._lock = threading.Condition(threading.RLock())  # RLock: a callback on a done future runs at once, in _next

    def submit(self, index: int, result, found) -> None:
        """Building `index` (its BuildingResult and the building it was planned on) to a worker."""
        with self._lock:
            if index not in self._futures and index not in self._waiting:
                self._waiting[index] = (result, found, self.config, self.scene.frame, self.out)
                self._next()

    def claim(self, index: int) -> bool:
        """Whether building `index` is not (or no longer) to be evaluated here: never submitted, or
        not started yet (then taken back)."""
        with self._lock:
            self._waiting.pop(index, None)
            return index not in self._futures

    def result(self, index: int, result, found) -> dict:
        self.submit(index, result, found)
        with self._lock:
            self._lock.wait_for(lambda: index in self._futures)  # it reaches a worker once one is free
            future = self._futures[index]
        return future.result()

    def renice(self, nice: int) -> None:
        """The running workers and those started from now on at `nice`, where the system allows it."""
        with self._lock:
            self._nice = nice
            for p in self._processes:
                if not p.is_alive():
                    continue
                try:
                    os.setpriority(os.PRIO_PROCESS, p.pid, nice)
                except (PermissionError, ProcessLookupError):  # no right to raise a priority / already gone
                    pass

    def _next(self) -> None:
        """Start waiting buildings while a worker is free (under the lock)."""
        while self._waiting and sum(not f.done() for f in self._futures.values()) < self.workers:
            index = next(iter(self._waiting))
            ctx = mp.get_context("forkserver")
            receive, send = ctx.Pipe(duplex=False)
            process = ctx.Process(target=_work, args=(send, self.scene, self._spacing, self._nice, self._waiting.pop(index)),
                                  daemon=True, name=f"aerotraj-evaluate-{index}")
            process.start()
            send.close()  # the worker holds the other end: its exit ends the pipe
            self._processes.append(process)
            future = self._futures[index] = Future()
            future.add_done_callback(self._done)
            threading.Thread(target=_receive, args=(process, receive, future), daemon=True, name=f"aerotraj-evaluate-{index}").start()
            self._lock.notify_all()

    def _done(self, _future) -> None:
        with self._lock:
            self._next()

    def __enter__(self) -> "BuildingEvaluator":
        return self

    def __exit__(self, *exc) -> None:
        with self._lock:
            self._waiting.clear()
            processes = list(self._processes)
        for p in processes:
            p.terminate()
            p.join()


def _receive(process, conn, future: Future) -> None:
    """A worker's result (or its error, or its death) into its future."""
    try:
        status, payload = conn.recv()
    except EOFError:
        status, payload = "error", f"the evaluation worker exited with code {process.join() or process.exitcode}"
    finally:
        conn.close()
    if status == "ok":
        future.set_result(payload)
    else:
        future.set_exception(RuntimeError(f"building evaluation failed: {payload}"))
