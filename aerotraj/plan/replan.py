"""Re-planning after a recalibration (paper, Fig. "re-calibration flight"): which cells the drone
covered before the drift began, the safe way back to the origin, and a tour over what is left.

The tour for the rest is the same TSP on the same graph, restricted to the cells still to scan, so
the sub-tours keep their order and LiDAR mounts.
"""

from __future__ import annotations

import numpy as np

from aerotraj.plan.collection import CollectionRun, PlannerConfig, path_stage, split_for_battery
from aerotraj.plan.flightplan import FlightPlan, Segment, SubTour


def plan_remaining(run: CollectionRun, remaining: dict[str, list[int]], cfg: PlannerConfig) -> FlightPlan | None:
    """Re-plan after a recalibration: per sub-graph, a TSP from the origin over the cell nodes still
    to scan (`remaining[surface]`, node indices of that graph), on the same metric closure; the
    sub-tours keep their order and mounts. None when nothing is left."""
    from aerotraj.plan.tsp import solve_tsp

    waypoints, segments, subtours = [], [], []
    for g in run.graphs:
        nodes = [n for n in remaining.get(g.surface, []) if n != 0]
        if not nodes:
            continue
        sub = [0] + nodes
        cost = g.cost[np.ix_(sub, sub)]
        order = [sub[i] for i in solve_tsp(cost, method=cfg.solver, budget=cfg.tsp_budget).order] if len(sub) >= 3 else sub
        pts, segs = path_stage(g, order)
        first = len(waypoints) - 1 if waypoints else 0
        waypoints = list(pts) if not waypoints else waypoints + list(pts[1:])
        segments += segs
        zero = (0.0, 0.0, -1.0) if g.surface == "roof" else (1.0, 0.0, 0.0)
        subtours.append(SubTour(g.surface, g.surface, first, len(waypoints) - 1, tuple(map(float, g.spin_axis)), zero, cfg.speed))
    if not waypoints:
        return None
    plan = FlightPlan(np.array(waypoints), segments, subtours, yaw=0.0, speed=cfg.speed, origin=run.plan.origin)
    if run.connector is not None:
        plan = split_for_battery(plan, run.connector, cfg.battery_s)
    first = {k: v for k, v in run.plan.meta.items() if k != "battery"}  # the first plan's swaps are not this one's
    plan.meta = {**first, **plan.meta, "kind": "recalibration", "remaining_cells": {k: len(v) for k, v in remaining.items()},
                 "length_m": plan.length, "duration_s": plan.duration}
    return plan


def cell_nodes_visited(run: CollectionRun, positions: np.ndarray, tolerance: float = 1.0) -> dict[str, set[int]]:
    """Per sub-graph, the cell nodes whose waypoint lies within `tolerance` of a flown position."""
    from scipy.spatial import cKDTree

    out = {}
    if len(positions) == 0:
        return {g.surface: set() for g in run.graphs}
    tree = cKDTree(np.asarray(positions, float))
    for g in run.graphs:
        d, _ = tree.query(g.points[1:], k=1)
        out[g.surface] = {int(i) + 1 for i in np.flatnonzero(d <= tolerance)}
    return out


class Replanner:
    """One building's recalibration bookkeeping: the cells still to scan, the return to the
    origin from wherever the drone is, and the plan for the rest."""

    def __init__(self, run: CollectionRun, cfg: PlannerConfig):
        self.run, self.cfg = run, cfg
        self.remaining = {g.surface: list(range(1, g.n_nodes)) for g in run.graphs}

    def covered(self, positions: np.ndarray) -> None:
        """Cells whose waypoints the drone passed (`positions`, before any drift) are done."""
        for surface, done in cell_nodes_visited(self.run, positions).items():
            self.remaining[surface] = [n for n in self.remaining[surface] if n not in done]

    def counts(self) -> dict[str, int]:
        return {k: len(v) for k, v in self.remaining.items()}

    def return_plan(self, here: np.ndarray, plan: FlightPlan, leg: int) -> FlightPlan | None:
        """From `here` (on `plan`'s leg `leg`) back to the origin, around the building, the LiDAR
        kept as that leg's tour had it (it is never rotated mid-tour). None when already there."""
        back = np.vstack([here, self.run.connector.via(here, plan.origin), plan.origin])
        back = back[np.r_[True, np.linalg.norm(np.diff(back, axis=0), axis=1) > 1e-6]]
        if len(back) < 2:
            return None
        tour = plan.tour_of_leg(leg)
        return FlightPlan(back, [Segment("transit", "transit")] * (len(back) - 1),
                          [SubTour("return", "transit", 0, len(back) - 1, tour.spin_axis, tour.azimuth_zero, self.cfg.speed)],
                          speed=self.cfg.speed, origin=plan.origin, meta={"kind": "return"})

    def rest(self) -> FlightPlan | None:
        return plan_remaining(self.run, self.remaining, self.cfg)
