"""How one experiments case runs: a simulated mission (aerotraj.mission.Mission), unmodified
KISS-ICP or the true poses on the same flight (the one frame loop with that backend), or a sweep cell; each
returns its figures measured against the scene's truth (this is the evaluator, which may read it).
A run of part of a flight (`Case.replay_s`) is judged on what its frames saw (`seen_truth`).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from aerotraj.eval.verdicts import HEAD_S

if TYPE_CHECKING:
    from aerotraj.eval.experiments import Case

SEEN_RADIUS = 0.3  # m: a run of part of the flight is judged on the truth within this of what its frames saw


def case_scene(case: Case):
    """The case's scene: the building preset (scaled for --quick) with the standard terrain and
    trees, and the preset's facade style (a curtain wall, a warehouse's cladding); or a scene
    preset of several buildings, at full size only (the stand-off and the trees' clearance from the
    walls do not scale, so the gaps between its buildings cannot either)."""
    from aerotraj.errors import require
    from aerotraj.world.building import Building
    from aerotraj.world.presets import BUILDING_PRESETS, building_preset, preset_facades, scene_preset
    from aerotraj.world.scene import make_scene

    def scaled(b: Building, s: float) -> Building:
        return Building(b.name, b.footprint * s, b.height * s, b.roof_shape, b.roof_height * s, b.ridge_direction, b.base * s,
                        tuple(h * s for h in b.holes))

    if case.building not in BUILDING_PRESETS:
        require(case.scale == 1.0, "scale", case.scale, f"a scene preset ({case.building}) flies at full size (1.0)")
        return scene_preset(case.building)
    b = building_preset(case.building)
    if case.scale != 1.0:
        b = b.map_parts(lambda p: scaled(p, case.scale))
    return make_scene([b], b.name, facades=preset_facades(case.building))


def _uplink(frames: int, nbytes: int, rate_hz: float) -> float:
    return round(nbytes * 8 / max(frames, 1) * rate_hz / 1e6, 3)


def _slam_errors(t: np.ndarray, errors: np.ndarray, whole: bool) -> dict:
    """Position RMSE against the truth over the run (only when it covered the whole flight) and over
    its first HEAD_S seconds (the piece the baselines fly)."""
    rmse = lambda e: round(float(np.sqrt(np.mean(np.square(e)))), 3) if len(e) else None  # noqa: E731
    return {"slam_error_m": rmse(errors) if whole else None, "slam_error_head_m": rmse(errors[t <= HEAD_S + 1e-6])}


def seen_truth(truth: np.ndarray, frames, max_range: float, radius: float = SEEN_RADIUS) -> np.ndarray:
    """The ground-truth points within `radius` of the returns (up to `max_range`, as the model keeps
    them) that `frames` took from their true poses: the part of the building a run of part of the
    flight can be judged on. Completeness over the whole building would count what it never flew
    past, and its nearest-neighbour queries from far-away truth are what made such runs slow."""
    from scipy.spatial import cKDTree

    from aerotraj.model.assemble import first_come

    cell = radius / 2  # one return per cell is enough to mark its neighbourhood as seen
    seen = []
    for f in frames:
        pts = f.points[np.einsum("ij,ij->i", f.points, f.points) <= max_range**2]
        world = pts @ f.pose_true[:3, :3].T + f.pose_true[:3, 3]
        seen.append(world[first_come(world, cell)])
    if not seen or not sum(map(len, seen)):
        return truth[:0]
    seen = np.vstack(seen)
    d, _ = cKDTree(seen[first_come(seen, cell)]).query(truth, k=1, distance_upper_bound=radius, workers=1)
    return truth[np.isfinite(d)]


def _evaluate_part(crop, frames, max_range: float) -> dict:
    from aerotraj.report_eval import quality

    if crop is None:
        return quality(None)
    building, model, truth = crop
    return quality((building, model, seen_truth(truth, frames, max_range)))


def run_mission(case: Case, work: Path, progress) -> dict:
    """The case's mission, one drone flying every building of its scene in turn; a building's
    figures, or for a scene of several {"buildings": {name: its figures}} with the mission's flight time."""
    from aerotraj.errors import require
    from aerotraj.mission import Mission, MissionConfig
    from aerotraj.report_eval import TRUTH_SPACING
    from aerotraj.sim.conditions import sim_config
    from aerotraj.sim.flight import fly

    scene = case_scene(case)
    require(case.replay_s is None or len(scene.buildings) == 1, "replay_s", case.replay_s, f"a piece of the flight needs a scene of one building ({case.building})")
    config = MissionConfig(**case.config)
    flights = []  # (plan, flight) as flown

    def keep(plan, flight):  # the flights, whose truth the cloud's trajectory is compared with
        if case.replay_s is not None and not flights:  # the same flight (seed), stopped after replay_s
            flight = fly(scene, plan, flight.spec, seed=flight.seed, config=sim_config(config.conditions, config.gnss, duration=case.replay_s, sweep=config.sweep))
        flights.append((plan, flight))
        return flight

    mission = Mission(scene, config, work, progress, on_flight=keep, known_buildings=scene.buildings).run()
    truth_all = scene.truth_points(TRUTH_SPACING)
    figures = [_building_figures(case, config, scene, mission, i, flights, truth_all) for i in range(len(mission.results))]
    if len(figures) == 1:
        return figures[0]
    return {"buildings": {r.name: f for r, f in zip(mission.results, figures)}, "flight_time_s": round(mission.flight_time_s, 1),
            "recalibrations": sum(f["recalibrations"] for f in figures)}


def _building_figures(case: Case, config, scene, mission, i: int, flights, truth_all) -> dict:
    """Building `i` of the mission judged on its own truth, and its first collection flight's SLAM error."""
    from aerotraj.cloud.pipeline import PipelineConfig
    from aerotraj.report_eval import crop_to_building, model_points, quality, shape_quality, truth_match

    r = mission.results[i]
    flight = next(f for plan, f in flights if plan is r.plans[0])  # its first collection flight
    truth_name = truth_match(scene, mission.buildings[i])
    model = model_points(r.summary)
    crop = crop_to_building(scene, truth_name, model, truth_all)
    if case.replay_s is None:
        q = {**quality(crop), **shape_quality(scene, truth_name, model, truth_all)}
    else:
        q = _evaluate_part(crop, (f for _, f in flight.strided(config.frame_stride)), PipelineConfig().model_max_range)
    # The first collection flight (no recon: each building's flights start the clock at 0, laid end to end by
    # time_shift_s): its frames' cloud poses against the truth.
    first = next(s for s in mission.segments if s.kind == "collection" and s.building == r.name)
    traj = np.load(r.summary["trajectory"])
    traj = traj[traj[:, 0] <= first.t1 - r.time_shift_s + 1e-6]
    k = np.clip(np.rint(traj[:, 0] * mission.spec.rate_hz).astype(int), 0, len(flight) - 1)
    truth = np.array([flight.sensor_pose(j)[:3, 3] for j in k]).reshape(-1, 3)
    errors = np.linalg.norm(traj[:, 2:].reshape(-1, 3, 4)[:, :, 3] - truth, axis=1)
    drift = sum(e.get("event") == "excessive_drift" for e in r.summary.get("events", []))
    return {"accuracy_m": q["accuracy_m"], "completeness_m": q["completeness_m"],
            **{k: q[k] for k in ("shape_accuracy_m", "shape_completeness_m") if k in q}, "flight_time_s": round(r.flight_time_s, 1),
            "recalibrations": len(r.recalibrations), "drift_events": drift, "uplink_mbps": _uplink(r.frames, r.bytes, mission.spec.rate_hz),
            **_slam_errors(traj[:, 0], errors, whole=case.replay_s is None),
            "frames_streamed": r.frames, "planned_length_m": round(r.plans[0].length, 1), "model_points": q.get("model_points", 0),
            **(_lod2_roof(scene, mission.buildings[i], truth_name, model, q.get("alignment")) if case.replay_s is None else {})}


def _lod2_roof(scene, building, truth_name: str | None, model, alignment: dict | None) -> dict:
    """The building's LOD2 solid fitted to the model (aerotraj.report_lod2, as the demo writes it):
    its roofs' RMS distance to the true roofs, placed and after the model's rigid fit onto the truth."""
    from aerotraj.errors import InputError
    from aerotraj.model.lod2 import lod2_models
    from aerotraj.model.lod2_fit import refine_parts
    from aerotraj.report_lod2 import parts_distances

    if model is None or not len(model):
        return {}
    try:
        first = lod2_models(building, {"source": "given"})
    except InputError as exc:
        return {"lod2": f"not modelled: {exc}"}
    d = parts_distances(refine_parts(first, model), first, model, scene, {"truth": truth_name, "alignment": alignment})
    return {"lod2_roof_rms_m": d.get("roof_rms_m"), "lod2_roof_shape_rms_m": d.get("roof_shape_rms_m")}


class TruePositioning:
    """Evaluation only: every frame at its true pose (the frames come deskewed by the true motion),
    for the ceiling that positioning alone limits. A `Positioning` (aerotraj.slam.backends) by duck
    typing, registered as "true-pose" when first used, so the library never ships it."""

    name = "true-pose"
    deferred, drift_recalibrates, gps_heading = False, False, False
    online_trajectory = None

    def __init__(self, config, context):
        self.config, self.context = config, context

    def start_session(self, index, frame, start, anchored) -> None:
        """The truth has no session state."""

    def pose(self, frame):
        return frame.pose_true

    def finish(self, t, sessions, poses):
        return poses, {}

    def summary(self) -> dict:
        return {}


# long: plan, fly and feed the loop frame by frame, judged whole or in part like the missions
def run_replay(case: Case, work: Path, progress) -> dict:
    """AeroTraj's planned flight (its first `case.replay_s` seconds when set) through the one frame
    loop with another positioning, every streamed frame uncompressed (the paper's SLAM baselines
    took raw LiDAR), model assembled like the cloud's: unmodified KISS-ICP (`case.method`
    "kiss-icp", its own deskew) or the true poses with each point moved by the true motion of its
    sweep ("true-pose": the ceiling of a perfect positioning)."""
    from aerotraj.cloud.frameloop import FrameLoop, PipelineConfig
    from aerotraj.lidar import preset
    from aerotraj.mission import MissionConfig
    from aerotraj.plan.collection import PlannerConfig, run_collection
    from aerotraj.report_eval import TRUTH_SPACING, crop_to_building, quality, shape_quality
    from aerotraj.sim.conditions import sim_config
    from aerotraj.sim.flight import fly
    from aerotraj.slam.backends import positioning_names, register_positioning

    if "true-pose" not in positioning_names():
        register_positioning("true-pose", TruePositioning)
    scene = case_scene(case)
    cfg = MissionConfig(**case.config)
    spec = preset(cfg.lidar)
    building = scene.buildings[0]
    plan = run_collection(building, spec, PlannerConfig(density=cfg.density, distance=cfg.distance, speed=cfg.speed)).plan
    flight = fly(scene, plan, spec, seed=cfg.seed * 1000 + 1, config=sim_config(cfg.conditions, cfg.gnss, sweep=cfg.sweep))
    pipe = PipelineConfig(density=cfg.density, positioning=case.method, detect_drift=False)
    loop = FrameLoop(pipe)
    n = len(flight) if case.replay_s is None else min(len(flight), int(np.floor(case.replay_s * spec.rate_hz + 1e-9)) + 1)
    t, errors, flown = [], [], []
    whole = n == len(flight)
    for k, frame in flight.strided(cfg.frame_stride, stop=n):
        if not whole:  # a part is judged on what it saw (seen_truth); a whole flight's frames would not fit
            flown.append(frame)
        if case.method == "true-pose":
            frame.points, frame.point_time = flight.true_points(frame).astype(np.float32), None
        _, pose = loop.step(frame, 0, frame.pose_true)  # the take-off pose, as the cloud pipeline uses
        t.append(frame.t)
        errors.append(float(np.linalg.norm(pose[:3, 3] - frame.pose_true[:3, 3])))
        progress(f"{case.method} {building.name}", k + 1, n)
    model, truth_all = loop.finish().model, scene.truth_points(TRUTH_SPACING)
    crop = crop_to_building(scene, building.name, model.xyz, truth_all)
    q = {**quality(crop), **shape_quality(scene, building.name, model.xyz, truth_all)} if whole else _evaluate_part(crop, flown, pipe.model_max_range)
    return {"accuracy_m": q["accuracy_m"], "completeness_m": q["completeness_m"],
            **{k: q[k] for k in ("shape_accuracy_m", "shape_completeness_m") if k in q},
            "flight_time_s": round(plan.duration if whole else float(flight.frame_times[n - 1]), 1), "recalibrations": 0,
            **_slam_errors(np.array(t), np.array(errors), whole), "replayed_s": round(float(flight.frame_times[n - 1]), 1),
            "frames_streamed": len(errors), "model_points": q.get("model_points", 0)}


def run_sweep(case: Case, work: Path, progress) -> dict:
    try:
        from aerotraj.eval.sweep_cell import SweepCell, evaluate_cell
    except ImportError:
        return {"skipped": "not run: aerotraj.eval.sweep (the parameter sweep) is not in this tree"}
    out = evaluate_cell(SweepCell(**case.config))
    return {k: out.get(k) for k in ("slam_error_m", "accuracy_m", "completeness_m", "flight_time_s")}
