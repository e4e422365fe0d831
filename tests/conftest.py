"""Shared test helpers: simulated flights that several test files build their fixtures from.

What a bench also uses stays in aerotraj.eval and is imported from there; what only tests use is here.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from aerotraj.frame import Frame
from aerotraj.geo import LocalFrame
from aerotraj.plan.flightplan import FlightPlan
from aerotraj.trajectory import Trajectory


def _import_cjio_keeping_json_intact() -> None:
    """cjio.cityjson replaces the json module's float encoder when imported (it rounds floats),
    which would cut every GeoJSON, plan export and recording written after it in the same test
    process to a few decimals. Import it once here and put the encoder back; test_cityjson reads
    with cjio, nothing in aerotraj imports it."""
    import json.encoder

    saved = json.encoder.c_make_encoder
    try:
        import cjio.cityjson  # noqa: F401
    except ImportError:
        pass
    finally:
        json.encoder.c_make_encoder = saved
        if hasattr(json.encoder, "float"):
            del json.encoder.float  # cjio's FloatEncoder; the module's own float is the builtin


_import_cjio_keeping_json_intact()


# The files that take minutes, longest first. `bin/test` hands whole files to its workers in
# collection order (--dist loadfile --no-loadscope-reorder): these start first, and the many
# short files (most tests first, as xdist's own order) fill in, so no long file is left to run
# alone at the end while the other worker idles.
LONG_FILES = ("test_mission.py", "test_sweep.py", "test_parallel_mission.py", "test_recon.py", "test_experiments.py", "test_cloud.py")


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONG_FILES)}
    tests_in = Counter(item.path.name for item in items)
    items.sort(key=lambda item: (rank.get(item.path.name, len(rank)), -tests_in[item.path.name]))  # stable: files stay whole


@dataclass
class SimulatedFlight:
    """Frames of a simulated flight plus what the estimators are judged against."""

    frames: list[Frame]
    truth: Trajectory  # world <- sensor at each frame
    origin: LocalFrame
    plan: FlightPlan


def loop_flight(duration: float, seed: int = 0, scene: str = "small-rect", lead_in: float | None = None, gps=None) -> SimulatedFlight:
    """Simulate the first `duration` s of `loop_plan` around a preset scene (one ray-casting thread)."""
    from aerotraj.eval.bench_odometry import loop_plan
    from aerotraj.lidar import preset
    from aerotraj.sim.flight import SimConfig, fly
    from aerotraj.world.presets import scene_preset

    world = scene_preset(scene)
    plan = loop_plan(world, lead_in=lead_in)
    config = SimConfig(duration=duration, nthreads=1) if gps is None else SimConfig(duration=duration, nthreads=1, gps=gps)
    flight = fly(world, plan, preset("ouster-os1-64"), seed=seed, config=config)
    return SimulatedFlight(list(flight.frames()), flight.trajectory(), flight.frame, plan)


def recon_flight(scene, lidar: str = "ouster-os1-64", seed: int = 0, every: int = 1, profile: str | None = None, config=None):
    """`recon_flights` with one config: (ReconResult, plan)."""
    from aerotraj.eval.bench_recon import recon_flights

    results, plan = recon_flights(scene, {"run": config}, lidar, seed, every, profile)
    return results["run"], plan


def read_las(path) -> np.ndarray:
    """A LAS tile's points (N, 3) in metres (the header CRS's linear unit), shifted so the tile's
    lower-left corner is the origin: a stitched cloud in a local frame."""
    import laspy

    las = laspy.read(str(path))
    crs = las.header.parse_crs()
    unit = crs.axis_info[0].unit_conversion_factor if crs is not None else 1.0
    pts = np.column_stack([las.x, las.y, las.z]).astype(float) * unit
    pts[:, :2] -= pts[:, :2].min(axis=0)
    return pts


TRUTH_ATTRIBUTES = frozenset({"buildings", "mesh", "truth_points", "ground_height", "boxes", "bounds"})
TRUTH_READERS = ("aerotraj.sim", "aerotraj.world", "aerotraj.report", "aerotraj.eval")  # the simulator and the evaluator


class TruthGuard:
    """A scene whose ground truth (buildings, meshes, terrain) may be read only by the simulator and
    the evaluator: anyone else touching it fails the test. What a user gives (area of interest,
    nominal height, take-off point, mission frame, name) stays readable."""

    def __init__(self, scene):
        object.__setattr__(self, "_scene", scene)

    def __reduce__(self):  # guarded in the report's evaluation workers too (aerotraj.report_eval)
        return TruthGuard, (self._scene,)

    def __getattr__(self, name):
        import sys

        if name in TRUTH_ATTRIBUTES:
            caller = sys._getframe(1).f_globals.get("__name__", "")
            if caller.startswith("aerotraj") and not caller.startswith(TRUTH_READERS):
                raise AssertionError(f"{caller} read the scene's ground truth ({name})")
        return getattr(self._scene, name)


@pytest.fixture
def running(tmp_path):
    """`running(config=None, ssl_ctx=None, data=None)`: a started LocalService (the cloud on
    loopback, in its own folder unless `data` is given); all stopped after the test."""
    from aerotraj.cloud.local import LocalService

    made = []

    def start(config=None, ssl_ctx=None, data: Path | None = None) -> LocalService:
        made.append(LocalService(data or tmp_path / f"data{len(made)}", config, ssl_ctx).start())
        return made[-1]

    yield start
    for r in made:
        r.stop()
