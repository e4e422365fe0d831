"""Each building's evaluation for the report, in worker processes: its point model against the
truth (as placed and after the rigid fit), its mesh (written, then measured as the model is) and
its LOD2 parts.

A building's evaluation reads only its own cloud session's files, so it can start as soon as that
session has ended, while the drone flies on: `BuildingEvaluator(nice=EVAL_NICE)` takes the
buildings as the mission ends them (`submit`; not the last one, which no flight follows), one at a
time, behind the flight's processes (the cloud's refinement worker is at nice 10), on the CPU they
leave; a worker cannot raise its priority again, so a building it has started stays at nice 19
to its end. Once the mission has ended, the
report hands what that one has not started to an evaluator at the normal priority (`claim`), whose
workers run them side by side with each other and with the merged model's files. Each figure
comes from the same functions as in the report's own process and none reads a clock: the report is
the same whichever worker evaluated a building, and when.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
from concurrent.futures import Future, ProcessPoolExecutor
from pathlib import Path
from types import SimpleNamespace

EVAL_NICE = 19  # during the mission: below the refinement worker's nice 10, the evaluation takes what the flight leaves
WORKERS = 2  # the buildings evaluated at once after the mission

_state: dict = {}  # a worker's scene and its truth samples, from the initializer


def _start(scene, spacing: float, nice: int) -> None:
    os.nice(nice)
    _state["scene"], _state["truth"] = scene, scene.truth_points(spacing)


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
    """`evaluate_building` of a mission's buildings on `workers` processes at `nice`; `with` it,
    `submit` buildings, then `result` each (submitted then if it was not). A building waits here
    until a worker is free (not in the pool's queue), so that `claim` can still take it back."""

    def __init__(self, scene, config, out: Path, truth_spacing: float, workers: int = WORKERS, nice: int = 0):
        self.scene, self.config, self.out, self.workers = scene, config, Path(out), workers
        self._pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("forkserver"), initializer=_start,
                                         initargs=(scene, truth_spacing, nice))
        self._futures: dict[int, Future] = {}  # each building's, once it was handed to the pool
        self._waiting: dict[int, tuple] = {}  # submitted, no worker free yet: index -> its arguments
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
            self._lock.wait_for(lambda: index in self._futures)  # it reaches the pool once a worker is free
            future = self._futures[index]
        return future.result()

    def _next(self) -> None:
        """Hand waiting buildings to the pool while a worker is free (under the lock)."""
        while self._waiting and sum(not f.done() for f in self._futures.values()) < self.workers:
            index = next(iter(self._waiting))
            try:
                future = self._pool.submit(evaluate_building, *self._waiting.pop(index))
            except Exception as exc:  # a broken pool (a worker died): its result raises it
                future = Future()
                future.set_exception(exc)
            self._futures[index] = future
            self._lock.notify_all()
            future.add_done_callback(self._done)

    def _done(self, _future) -> None:
        with self._lock:
            self._next()

    def __enter__(self) -> "BuildingEvaluator":
        return self

    def __exit__(self, *exc) -> None:
        with self._lock:
            self._waiting.clear()
        self._pool.shutdown(cancel_futures=True)
