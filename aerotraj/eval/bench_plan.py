"""`aerotraj bench plan`: the planner per preset building, next to the paper's and the issue's goals.

Per building: graph nodes, tour length, flight duration at 1 m/s, planning time, proven TSP gap,
the paper's MTZ ILP on the same sub-graphs (tsp.benchmark_tsp), the recon flight over the building,
the AeroTraj-st rectilinear baseline, and the minimum clearance. Paper (Table "Trajectory
planning"): small building 50x50x20 m: AeroTraj 864 s total (including recon and re-calibration,
about 150 s), AeroTraj-st 900 s; large building 100x50x20 m: 1430 s and 1520 s.

`--building FILE` (a GeoJSON or .osm file, e.g. tests/data/helsinki-block.osm) plans every building
of the file instead, as `aerotraj plan --building FILE` does (among the file's other buildings, the
LiDAR preset's recommended distance and speed, `--margin` and `--default-height` as plan's), and reports per building the
planning time (wall clock, and the process's CPU time, which a loaded machine does not stretch), cells, path length, the closest approach to any of its parts' surfaces and to the
other buildings', and the planner's coverage check (`aerotraj.plan.verify`: the cells below the
density, and of them those out of reach at the stand-off), against issue 23's goals (FILE_GOALS).
"""

from __future__ import annotations

import os
import time

from aerotraj.defaults import DEFAULT_LIDAR, PLAN_MARGIN

PAPER = {
    "small-rect": {"aerotraj_total_s": 864, "aerotraj_st_s": 900, "recon_and_recalibration_s": 150},
    "large-rect": {"aerotraj_total_s": 1430, "aerotraj_st_s": 1520},
}
GOALS = {"planning_s": 2.0, "gap": 0.01, "speedup_vs_mtz": 10.0}
# Issue 23: each building of a real block plans in <= 3 s, >= distance - 1 m from every surface, every cell at the density.
FILE_GOALS = {"planning_s": 3.0, "clearance_below_distance_m": 1.0}


def bench_building(name: str, lidar: str = DEFAULT_LIDAR, mtz_nodes: int = 1000) -> dict:
    from aerotraj.lidar import preset
    from aerotraj.plan.baseline import plan_rectilinear
    from aerotraj.plan.clearance import min_clearance
    from aerotraj.plan.collection import PlannerConfig, run_collection
    from aerotraj.plan.recon import plan_recon
    from aerotraj.eval.bench_tsp import benchmark_tsp
    from aerotraj.world.presets import building_preset

    b = building_preset(name)
    spec = preset(lidar)
    t0 = time.perf_counter()
    run = run_collection(b, spec, PlannerConfig())
    planning = time.perf_counter() - t0
    plan = run.plan
    tours = {}
    for g, tour in zip(run.graphs, run.tours):
        mtz = benchmark_tsp(g.cost, mtz_nodes=mtz_nodes)
        tours[g.surface] = {
            "nodes": g.n_nodes,
            "edges": len(g.edges),
            "flown_length_m": plan.meta["tours"][g.surface]["length_m"],
            "tsp_objective": tour.objective,
            "tsp_gap": tour.gap,
            "tsp_s": tour.seconds,
            "tsp_work": tour.work,
            "mtz_objective": mtz["mtz"]["objective"],
            "mtz_gap": mtz["mtz"]["gap"],
            "mtz_s": mtz["mtz"]["seconds"],
            "mtz_optimal": mtz["mtz"]["optimal"],
            "speedup_vs_mtz": mtz["speedup"],
            "default_no_longer_than_mtz": mtz["default_no_longer"],
        }
    recon = plan_recon([b], spec, nominal_roof_height=b.top)
    base = plan_rectilinear(b, spec)
    parallel = run_collection(b, spec, PlannerConfig(parallel_penalty=20.0)).plan
    out = {
        "graph_nodes": sum(t["nodes"] for t in tours.values()),
        "length_m": plan.length,
        "duration_s_at_1mps": plan.length / 1.0,
        "planning_s": planning,
        "max_gap": max(t["tsp_gap"] for t in tours.values()),
        "parallel_fraction": plan.parallel_fraction(),
        "min_clearance_m": min_clearance(plan, b),
        "unreachable_cells": sum(len(g.unreachable) for g in run.graphs),
        "recon_s": recon.duration,
        "collection_plus_recon_s": plan.duration + recon.duration,
        "rectilinear_st_s": base.duration,
        "rectilinear_st_parallel_fraction": base.parallel_fraction(),
        "lambda20_s": parallel.duration,
        "lambda20_parallel_fraction": parallel.parallel_fraction(),
        "tours": tours,
    }
    if name in PAPER:
        out["paper"] = PAPER[name]
    return out


def bench_file(path: str, lidar: str = DEFAULT_LIDAR, margin: float = PLAN_MARGIN, select: list[str] | None = None,
               default_height: float | None = None) -> dict:
    """Every building of a GeoJSON or .osm file (or those `select` names, as `plan --id`) planned as
    `aerotraj plan --building FILE [--default-height H]` plans it."""
    import numpy as np

    from aerotraj.lidar import preset, recommended
    from aerotraj.plan.collection import PlannerConfig, run_collection
    from aerotraj.plan.verify import verify_plan
    from aerotraj.plan.clearance import min_clearance
    from aerotraj.world.building import read_buildings
    from aerotraj.world.neighbours import among

    import open3d  # noqa: F401  the clearance's library, imported once per process: not the first building's planning time

    got = read_buildings(path, select=select, default_height=default_height)
    others = read_buildings(path, got.frame, default_height=default_height).buildings if select else got.buildings
    spec, rec = preset(lidar), recommended(lidar)
    cfg = PlannerConfig(distance=rec.distance, speed=rec.speed, margin=margin)
    need = cfg.distance - FILE_GOALS["clearance_below_distance_m"]
    rows = []
    for b in got.buildings:
        a = among(b, others, cfg.distance)
        t0, c0 = time.perf_counter(), time.process_time()
        run = run_collection(a, spec, cfg)
        seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
        check = verify_plan(run.plan, a, spec, cfg.density, cfg.distance, cfg.margin)
        cov = check["coverage"]
        rows.append({"id": b.osm_id, "name": b.name, "parts": len(b.parts), "faces": len(b.faces()), "top_m": round(b.top, 2),
                     "roof_shape": b.roof_shape, "planning_s": round(seconds, 3), "planning_cpu_s": round(cpu, 3),
                     "cells": sum(t["cells"] for t in run.plan.meta["tours"].values()), "length_m": round(run.plan.length, 1),
                     "neighbours": len(getattr(a, "neighbours", ())), "own_clearance_m": round(min_clearance(run.plan, b), 3),
                     "min_clearance_m": round(check["min_clearance_m"], 3), "clear": check["min_clearance_m"] >= need,
                     "coverage_cells": cov["cells"], "below_density": cov["below_density"], "out_of_reach": cov["out_of_reach"],
                     "min_density": cov["min_density"], "covered": cov["below_density"] == 0,
                     "reachable_covered": cov["below_density"] == cov["out_of_reach"]})
    secs, cpu = [r["planning_s"] for r in rows], [r["planning_cpu_s"] for r in rows]
    return {"file": str(path), "lidar": lidar, "goals": FILE_GOALS, "planner": {"distance": cfg.distance, "speed": cfg.speed,
            "margin": cfg.margin, "density": cfg.density}, "warnings": got.warnings, "buildings": rows,
            "summary": {"buildings": len(rows), "max_planning_s": max(secs), "median_planning_s": float(np.median(secs)),
                        "min_clearance_m": min(r["min_clearance_m"] for r in rows), "clearance_needed_m": need,
                        "all_clear": all(r["clear"] for r in rows), "worst_density": min(r["min_density"] for r in rows),
                        "all_covered": all(r["covered"] for r in rows), "all_reachable_covered": all(r["reachable_covered"] for r in rows),
                        "out_of_reach": sum(r["out_of_reach"] for r in rows),
                        "all_within_planning_s": max(secs) <= FILE_GOALS["planning_s"],
                        # the CPU seconds: the wall clock of a loaded machine stretches with the others' work
                        "max_planning_cpu_s": max(cpu), "all_within_planning_cpu_s": max(cpu) <= FILE_GOALS["planning_s"]}}


def run(building: str = "", margin: float = PLAN_MARGIN, default_height: float = 0.0) -> dict:
    """The presets (MTZ, recon and baselines beside), or with `building` every building of that file
    (`bench_file`; `default_height` > 0: plan's --default-height)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if building:
        return bench_file(building, margin=margin, default_height=default_height or None)
    from aerotraj.world.presets import BUILDING_PRESETS

    per = {name: bench_building(name) for name in BUILDING_PRESETS}
    t = [tt for b in per.values() for tt in b["tours"].values()]
    return {
        "goals": GOALS,
        "buildings": per,
        "summary": {
            "max_planning_s": max(b["planning_s"] for b in per.values()),
            "max_gap": max(b["max_gap"] for b in per.values()),
            "min_speedup_vs_mtz": min(x["speedup_vs_mtz"] for x in t),
            "default_never_longer_than_mtz": all(x["default_no_longer_than_mtz"] for x in t),
            "small_rect_total_s_vs_paper_864": per["small-rect"]["collection_plus_recon_s"] if "small-rect" in per else None,
        },
    }
