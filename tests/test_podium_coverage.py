"""A tower on a podium hides the podium's roof strip at its foot from above: the planner's
coverage counts that (occlusion.Sight), and the roof tour gets viewpoints that see the strip."""

from __future__ import annotations

import numpy as np

from aerotraj.lidar import preset
from aerotraj.plan.collection import PlannerConfig, run_collection
from aerotraj.plan.occlusion import Sight, seen_density
from aerotraj.plan.unfold import mount_rotation, surface_density
from aerotraj.plan.verify import verify_plan
from aerotraj.world.building import Building
from aerotraj.world.parts import PartedBuilding
from aerotraj.world.presets import rect

SPEC = preset("ouster-os1-64")
# The tower-on-podium preset at the quick experiments' 0.4x: a 12 x 8 podium, 3.2 m, and a 4.8 m
# tower to 12 m standing 0.8 m from the podium's north edge, 1.2 m from its east edge.
PODIUM = PartedBuilding("tower-on-podium", (Building("podium", rect(12, 8), 3.2), Building("tower", rect(4.8, 4.8, 2.4, 0.8), 8.8, base=3.2)))
NORTH_STRIP = np.array([[x, 3.6, 3.2] for x in (0.5, 2.4, 4.3)])  # the podium's roof between the tower and its north edge
UP = np.array([[0.0, 0.0, 1.0]] * 3)


def test_the_tower_hides_the_strip_at_its_foot_from_above_it():
    sight = Sight(PODIUM)
    over_tower, over_strip = np.array([1.2, 0.4, 32.0]), np.array([2.4, 3.6, 32.0])
    assert not sight.free(np.repeat(over_tower[None], 3, axis=0), NORTH_STRIP).any()
    assert sight.free(np.repeat(over_strip[None], 3, axis=0), NORTH_STRIP).all()
    # The density model alone has the strip covered from over the tower; with the tower in the way, not at all.
    R = mount_rotation([0.0, 1.0, 0.0])
    assert (surface_density(SPEC, over_tower[None, None], R, NORTH_STRIP[None], UP[None]) > 7.5).all()
    assert not seen_density(SPEC, sight, over_tower[None], R, NORTH_STRIP, UP).any()


def test_the_roof_tour_sees_the_podium_roof_behind_the_tower():
    cfg = PlannerConfig()
    run = run_collection(PODIUM, SPEC, cfg)
    roof = run.plan.meta["tours"]["roof"]["occlusion"]
    assert roof["viewpoints"] >= 1 and roof["hidden_samples"] == 0
    got = verify_plan(run.plan, PODIUM, SPEC, cfg.density)
    assert got["coverage"]["below_density"] == 0 and got["min_clearance_m"] >= cfg.distance - cfg.margin - 1e-6
    # Without the added viewpoints the tower hides the strip from the roof tour.
    g = next(g for g in run.graphs if g.surface == "roof")
    grid = g.points[1:len(g.cells) - g.viewpoints + 1]
    seen = seen_density(SPEC, Sight(PODIUM), grid, mount_rotation(g.spin_axis), NORTH_STRIP, UP).max(axis=0)
    assert (seen < cfg.density).all()


def test_a_building_that_hides_nothing_from_its_tours_gets_no_viewpoints():
    run = run_collection(Building("box", rect(12, 8), 6.0), SPEC, PlannerConfig())
    assert all(t["occlusion"] == {"viewpoints": 0, "hidden_samples": 0, "sample_spacing_m": 0.5} for t in run.plan.meta["tours"].values())
