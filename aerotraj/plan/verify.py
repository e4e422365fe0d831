"""What a collection plan achieves on its building, as `aerotraj plan` reports it: the closest
approach to the surface (`clearance.min_clearance`) and the best one-frame density on every 1 m²
cell of every face (`collection.analytic_coverage`: the planner's density model, with the building
itself in the way where it stands between a frame and a cell: `occlusion.Sight`), in total and, for a building of several parts (`aerotraj.world.parts.PartedBuilding`), per part: its
clearance from the whole part, its exposed faces' coverage.
"""

from __future__ import annotations

import numpy as np

from aerotraj.lidar import LidarSpec
from aerotraj.plan.clearance import min_clearance
from aerotraj.plan.collection import analytic_coverage
from aerotraj.plan.flightplan import FlightPlan
from aerotraj.plan.occlusion import Sight

STEP = 0.5  # m between the frames the coverage is evaluated at (fewer than the LiDAR takes: a lower bound)


def _coverage(plan: FlightPlan, faces: list, lidar: LidarSpec, density: float, sight: Sight) -> dict:
    best = analytic_coverage(plan, faces, lidar, step=STEP, sight=sight) if faces else np.zeros(0)
    return {"cells": int(len(best)), "below_density": int(np.sum(best < density)),
            "min_density": round(float(best.min()), 3) if len(best) else None}


def verify_plan(plan: FlightPlan, building, lidar: LidarSpec, density: float) -> dict:
    """{"min_clearance_m", "coverage": {step_m, density, cells, below_density, min_density}} and,
    for a building of several parts, "parts": one row per part (name, id, base_m, top_m, roof_shape, faces,
    min_clearance_m and its coverage)."""
    sight = Sight(building)
    covered = [_coverage(plan, faces, lidar, density, sight) for faces in building.part_faces()]
    mins = [c["min_density"] for c in covered if c["min_density"] is not None]
    out = {"min_clearance_m": min_clearance(plan, building),
           "coverage": {"step_m": STEP, "density": density, "cells": sum(c["cells"] for c in covered),
                        "below_density": sum(c["below_density"] for c in covered), "min_density": min(mins) if mins else None}}
    if len(building.parts) > 1:
        out["parts"] = [{"name": p.name, "id": p.osm_id, "base_m": round(p.base, 3), "top_m": round(p.top, 3), "roof_shape": p.roof_shape,
                         "faces": len(faces), "min_clearance_m": round(min_clearance(plan, p), 3), **c}
                        for p, faces, c in zip(building.parts, building.part_faces(), covered)]
    return out
