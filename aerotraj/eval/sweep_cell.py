"""One cell of the flight-parameter sweep (aerotraj.eval.sweep): a short collection pass along the
reference building's south wall at the cell's speed, distance and LiDAR orientation, positioned by
the one frame loop (aerotraj.cloud.frameloop) from the true start pose, its model measured on the
band of the wall the pass is meant to cover, and the whole building's planned flight time.
"""

from __future__ import annotations

import math
import os
import re
import time
from functools import lru_cache

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from aerotraj.defaults import DEFAULT_DENSITY, DEFAULT_DISTANCE, DEFAULT_LIDAR, DEFAULT_SPEED
from aerotraj.errors import require


SCENE = "small-rect"  # the reference building: its south wall is flown, its whole plan timed
PAPER_CHOICE = {"speed": 1.0, "distance": 20.0, "orientation_deg": 0.0}  # OS1-64 + Cartographer in AirSim
DEFAULT_SPEEDS = (0.5, 1.0, 2.0, 3.0)  # the paper's range 0.5-3 m/s
DEFAULT_DISTANCES = (10.0, 20.0, 30.0, 40.0)  # 10-40 m
DEFAULT_ORIENTATIONS = (0.0, 45.0, 90.0)  # parallel .. perpendicular
TABLE_KEYS = ("slam_error_m", "slam_end_error_m", "slam_drift_pct", "accuracy_m", "completeness_m", "flight_time_s", "swath_width_m")
MODEL_SPACING = 0.5  # m of flight between frames that go into the model
MARGIN = 2.0  # m around the judged band
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


class SweepCell(BaseModel):
    """One combination of the sweep. Units: m/s, m, degrees (an edge value: converted inside)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    lidar: str = DEFAULT_LIDAR
    speed: float = Field(DEFAULT_SPEED, gt=0, le=20)
    distance: float = Field(DEFAULT_DISTANCE, gt=0)
    orientation_deg: float = Field(0.0, ge=0, le=90)
    seed: int = Field(0, ge=0)
    pass_length: float = Field(20.0, gt=0, le=46, description="m of wall flown (the wall is 50 m; the judged band keeps 2 m from its ends)")
    density: float = Field(DEFAULT_DENSITY, gt=0, description="target points/m² per frame (the swath that is judged)")

    @property
    def key(self) -> str:
        """File-name-safe identity of the cell."""
        raw = f"{self.lidar}_v{self.speed:g}_d{self.distance:g}_o{self.orientation_deg:g}_s{self.seed}_L{self.pass_length:g}_r{self.density:g}"
        return re.sub(r"[^A-Za-z0-9_.-]", "-", raw)


# ------------------------------------------------------------------------------ per-process caches

@lru_cache(maxsize=1)
def _scene():
    from aerotraj.world.presets import scene_preset

    scene = scene_preset(SCENE)
    scene.mesh()  # built once per worker process
    return scene


@lru_cache(maxsize=1)
def _truth():
    return _scene().truth_points(0.2)


@lru_cache(maxsize=64)
def _planned(lidar: str, distance: float, density: float, speed: float) -> tuple[float, float]:
    """(scanning length, transit length) in metres of the reference building's collection plan,
    battery swaps included (they depend on the speed). The heuristic TSP is bounded by its kick
    budget, not the clock, so the figure is reproducible."""
    from aerotraj.lidar import preset
    from aerotraj.plan.collection import PlannerConfig, run_collection

    cfg = PlannerConfig(density=density, distance=distance, speed=speed, solver="heuristic")
    plan = run_collection(_scene().buildings[0], preset(lidar), cfg).plan
    lengths = plan.leg_lengths
    scan = np.array([s.orientation != "transit" for s in plan.segments])
    return float(lengths[scan].sum()), float(lengths[~scan].sum())


def swath_width(spec, distance: float, density: float, orientation_deg: float, step: float = 0.02) -> float:
    """Extent across the motion that one frame covers at `density` on the line through the foot of
    the perpendicular (lidar.py's definition of scan width: every spot in it gets the density when
    the sensor passes it), with the LiDAR turned `orientation_deg` about the surface normal from the
    parallel mount. Numeric between 0 and 90 degrees; at 0 it is scan_footprint's scan width, at 90
    its scan length."""
    from aerotraj.lidar import frame_density

    h = float(distance)
    reach = math.sqrt(max(spec.max_range**2 - h * h, 0.0))
    w = np.arange(-reach, reach + step / 2, step)
    th = math.radians(orientation_deg)
    # Surface point (along 0, across w) in the coordinates of the parallel mount turned by th.
    rho = frame_density(spec, h, w * math.sin(th), w * math.cos(th))
    ok = np.flatnonzero(rho >= density)
    return float(w[ok[-1]] - w[ok[0]]) if len(ok) else 0.0


def _pass_plan(cell: SweepCell, building):
    """The straight pass along the building's south wall (normal -y) with the cell's mount."""
    from aerotraj.plan.flightplan import FlightPlan, Segment, SubTour

    (x0, y0), (x1, _) = np.asarray(building.footprint).min(axis=0), np.asarray(building.footprint).max(axis=0)
    xc, z = (x0 + x1) / 2, building.base + building.height / 2
    half = cell.pass_length / 2
    y = y0 - cell.distance
    wp = np.array([[xc - half, y, z], [xc + half, y, z]])
    th = math.radians(cell.orientation_deg)
    # Turn the spin axis about the wall normal (y) from vertical towards the motion (+x); azimuth
    # zero faces the wall.
    axis = (math.sin(th), 0.0, math.cos(th))
    label = "parallel" if cell.orientation_deg < 45 else "perpendicular"
    tour = SubTour("pass", "sides", 0, 1, axis, (0.0, 1.0, 0.0), cell.speed)
    return FlightPlan(wp, [Segment("sides", label)], [tour], speed=cell.speed, meta={"kind": "sweep pass", "cell": cell.key})


# long: one cell's flight, odometry, model and band measures in order, as the module docstring describes them
def evaluate_cell(cell: SweepCell) -> dict:
    """Fly the cell's pass, run the odometry and the model assembly, measure against the truth."""
    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")
    from aerotraj.lidar import preset
    from aerotraj.cloud.frameloop import FrameLoop, PipelineConfig
    from aerotraj.model.metrics import evaluate
    from aerotraj.sim.flight import SimConfig, fly
    from aerotraj.eval.bench_odometry import drift_figures

    c0 = time.perf_counter()
    spec = preset(cell.lidar)
    require(cell.distance < spec.max_range, "distance", cell.distance, f"must be below the LiDAR's maximum range {spec.max_range} m")
    scene = _scene()
    building = scene.buildings[0]
    plan = _pass_plan(cell, building)
    flight = fly(scene, plan, spec, seed=cell.seed, config=SimConfig(nthreads=1))
    truth = flight.trajectory()
    # The model takes a frame every MODEL_SPACING metres of flight whatever the speed: a spot stays
    # in view for tens of frames, so coverage is unchanged, the per-voxel cap would drop most of the
    # rest, and the models of different speeds are built alike. The odometry sees every frame.
    every = max(1, round(MODEL_SPACING * spec.rate_hz / cell.speed))
    loop = FrameLoop(PipelineConfig(density=cell.density, model_every=every, model_max_range=math.inf, detect_drift=False,
                                    refine={"enabled": False}))
    for frame in flight.frames():
        loop.step(frame, 0, frame.pose_true)
    result = loop.finish()
    slam = drift_figures(loop.positioning.online_trajectory, truth)

    # The band of the wall this pass is meant to cover: the swath at the target density.
    width = swath_width(spec, cell.distance, cell.density, cell.orientation_deg)
    zc = plan.waypoints[0, 2]
    x_lo, x_hi = plan.waypoints[0, 0], plan.waypoints[1, 0]
    z_lo, z_hi = max(zc - width / 2, building.base + 0.5), min(zc + width / 2, building.top)
    y_wall = float(np.asarray(building.footprint)[:, 1].min())
    P, M = _truth(), result.model.xyz

    def box(X, grow):
        return ((X[:, 0] >= x_lo - grow) & (X[:, 0] <= x_hi + grow) & (X[:, 2] >= z_lo - grow) & (X[:, 2] <= z_hi + grow)
                & (X[:, 2] >= building.base + 0.5))

    # Accuracy: model points in the band (a wall misplaced by SLAM still counts: 4 m either side of
    # the wall plane) against the truth around it; completeness: the band's truth against the model
    # around it. The 2 m margins keep the band's edges from counting as errors.
    facing = P[:, 1] <= y_wall + 0.05
    band, truth_near = box(P, 0.0) & facing, box(P, MARGIN) & facing
    slab = np.abs(M[:, 1] - y_wall) <= 4.0
    in_band, model_near = box(M, 0.0) & slab, box(M, MARGIN) & slab
    if band.any() and in_band.any():
        accuracy = evaluate(M[in_band], P[truth_near]).accuracy.rmse
        completeness = evaluate(M[model_near], P[band]).completeness.rmse
    else:  # nothing of the wall was seen: as bad as it gets, but finite for the table
        accuracy = completeness = float(cell.distance)

    scan_len, transit_len = _planned(cell.lidar, cell.distance, cell.density, cell.speed)
    ratio = swath_width(spec, cell.distance, cell.density, 0.0) / max(width, 1e-9)
    flight_time = (scan_len * ratio + transit_len) / cell.speed
    return {
        "cell": cell.model_dump(),
        "key": cell.key,
        "slam_error_m": round(slam["rmse_m"], 4),
        "slam_end_error_m": round(slam["end_error_m"], 4),
        "slam_max_error_m": round(slam["max_error_m"], 4),
        "slam_drift_pct": round(slam["drift_pct"], 3),
        "distance_flown_m": slam["distance_flown_m"],
        "accuracy_m": round(float(accuracy), 4),
        "completeness_m": round(float(completeness), 4),
        "flight_time_s": round(float(flight_time), 1),
        "swath_width_m": round(width, 3),
        "frames": len(truth),
        "model_points": int(in_band.sum()),
        "truth_points": int(band.sum()),
        "odometry": {k: v for k, v in loop.positioning.odometry.stats.items() if v},
        "compute_s": round(time.perf_counter() - c0, 2),
    }


# ------------------------------------------------------------------------------------ the grid
