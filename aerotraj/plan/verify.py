"""What a collection plan achieves on its building, as `aerotraj plan` reports it: the closest
approach to the surface (`clearance.min_clearance`) and the best one-frame density on every 1 m²
cell of every face (`collection.analytic_coverage`: the planner's density model, with the building
itself in the way where it stands between a frame and a cell: `occlusion.Sight`), in total and, for a building of several parts (`aerotraj.world.parts.PartedBuilding`), per part: its
clearance from the whole part, its exposed faces' coverage. Given the stand-off, the cells below the
density that no viewpoint in front of them reaches are counted apart (`out_of_reach`): the point at
the stand-off in front of the cell, pushed out as the planner pushes its waypoints, is nearer than
distance - margin to a surface (the building's: the back of a deep notch; or a neighbour's across a
narrow street), or from where it is pushed to the mount that scans the cell (the sides tour's for a
wall) does not give it the density, or no safe path joins it to the plan (a pocket beside a
neighbour's bridge that the clearance closes all round).
"""

from __future__ import annotations

import numpy as np

from aerotraj.lidar import LidarSpec
from aerotraj.plan.clearance import Clearance, SafeConnector, min_clearance
from aerotraj.plan.collection import analytic_coverage, surface_samples
from aerotraj.plan.graph import LINK_TRIES
from aerotraj.plan.flightplan import FlightPlan
from aerotraj.plan.occlusion import Sight
from aerotraj.plan.unfold import surface_density

STEP = 0.5  # m between the frames the coverage is evaluated at (fewer than the LiDAR takes: a lower bound)


def _coverage(plan: FlightPlan, faces: list, lidar: LidarSpec, density: float, sight: Sight, connector: SafeConnector | None) -> dict:
    best = analytic_coverage(plan, faces, lidar, step=STEP, sight=sight) if faces else np.zeros(0)
    row = {"cells": int(len(best)), "below_density": int(np.sum(best < density)),
           "min_density": round(float(best.min()), 3) if len(best) else None}
    if connector is not None:
        below = np.flatnonzero(best < density)
        pts, normals = surface_samples(faces) if len(below) else (np.zeros((0, 3)),) * 2
        pts, normals = pts[below], normals[below]
        wp = connector.clearance.pushed_out(pts + normals * connector.distance, connector.distance)
        wall = np.abs(normals[:, 2]) < 1e-6  # a wall is scanned by the sides tour's mount, a roof face by any
        reached = np.zeros(len(pts), bool)
        for t in plan.tours:
            on = np.flatnonzero(wall if t.surface == "sides" else ~wall)
            rho = surface_density(lidar, wp[on], t.rotation(), pts[on], normals[on])
            reached[on] |= connector.clearance.viewpoints_ok(wp[on], connector.limit) & (rho >= density)
        k = np.flatnonzero(reached)
        reached[k] = _joined(connector, wp[k], plan.waypoints)
        row["out_of_reach"] = int(np.sum(~reached))
    return row


def _joined(connector: SafeConnector, views: np.ndarray, waypoints: np.ndarray) -> np.ndarray:
    """Which viewpoints a safe path joins to the plan: a straight leg to one of its LINK_TRIES nearest
    waypoints, or the connector's path to the nearest (a pocket the clearance closes all round is not)."""
    from scipy.spatial import cKDTree

    if not len(views):
        return np.zeros(0, bool)
    uniq, inv = np.unique(views.round(2), axis=0, return_inverse=True)
    n = min(LINK_TRIES, len(waypoints))
    near = cKDTree(waypoints).query(uniq, k=n)[1].reshape(len(uniq), n)
    ok = connector.segments_ok(np.repeat(uniq, n, axis=0), waypoints[near.ravel()]).reshape(-1, n).any(axis=1)
    bent = np.flatnonzero(~ok)
    ok[bent] = [via is not None for via in connector.find_many(uniq[bent], waypoints[near[bent, 0]])]
    return ok[inv.ravel()]


def verify_plan(plan: FlightPlan, building, lidar: LidarSpec, density: float, distance: float | None = None,
                margin: float | None = None) -> dict:
    """{"min_clearance_m", "coverage": {step_m, density, cells, below_density, min_density}} and,
    for a building of several parts, "parts": one row per part (name, id, base_m, top_m, roof_shape, faces,
    min_clearance_m and its coverage); with `distance` and `margin`, each coverage has `out_of_reach`
    too (of the cells below the density, those no viewpoint at the stand-off reaches)."""
    sight = Sight(building)
    reach = None if distance is None else SafeConnector(building, Clearance(building), distance, margin)
    covered = [_coverage(plan, faces, lidar, density, sight, reach) for faces in building.part_faces()]
    mins = [c["min_density"] for c in covered if c["min_density"] is not None]
    out = {"min_clearance_m": min_clearance(plan, building),
           "coverage": {"step_m": STEP, "density": density, "cells": sum(c["cells"] for c in covered),
                        "below_density": sum(c["below_density"] for c in covered), "min_density": min(mins) if mins else None}}
    if reach is not None:
        out["coverage"]["out_of_reach"] = sum(c["out_of_reach"] for c in covered)
    if len(building.parts) > 1:
        out["parts"] = [{"name": p.name, "id": p.osm_id, "base_m": round(p.base, 3), "top_m": round(p.top, 3), "roof_shape": p.roof_shape,
                         "faces": len(faces), "min_clearance_m": round(min_clearance(plan, p), 3), **c}
                        for p, faces, c in zip(building.parts, building.part_faces(), covered)]
    return out
