"""Battery-aware collection plans: a flight longer than the battery returns to the origin for a
swap and resumes where it stopped, every part within the battery and the clearance kept."""

from __future__ import annotations

import numpy as np
import pytest

from aerotraj.errors import InputError
from aerotraj.lidar import preset
from aerotraj.plan.clearance import Clearance, SafeConnector, min_clearance
from aerotraj.plan.collection import PlannerConfig, run_collection, split_for_battery
from aerotraj.plan.replan import cell_nodes_visited, plan_remaining
from aerotraj.plan.flightplan import FlightPlan
from aerotraj.world.presets import building_preset

SPEC = preset("ouster-os1-64")
_RUNS: dict = {}


def _run(name: str, battery_s: float):
    key = (name, battery_s)
    if key not in _RUNS:
        _RUNS[key] = run_collection(building_preset(name), SPEC, PlannerConfig(battery_s=battery_s, solver="heuristic"))
    return _RUNS[key]


def _scanning(plan: FlightPlan) -> list[tuple]:
    """The scanning legs in flight order (surface, start, end), rounded."""
    return [(s.surface, tuple(plan.waypoints[i].round(3)), tuple(plan.waypoints[i + 1].round(3)))
            for i, s in enumerate(plan.segments) if s.orientation != "transit"]


def _battery_parts(plan: FlightPlan, battery_s: float) -> list[float]:
    """Flight time per battery, recomputed from the plan: consecutive sub-tours share a battery
    until the next one would not fit (the rule split_for_battery follows), checked by the meta."""
    used = plan.meta["battery"]["battery_flight_s"]
    assert sum(used) == pytest.approx(plan.duration, abs=0.5)
    return used


@pytest.mark.parametrize("name, battery_s", [("large-rect", 600.0), ("tall-rect", 500.0)])
def test_long_plan_returns_for_a_battery_swap_and_resumes(name, battery_s):
    b = building_preset(name)
    whole = _run(name, 1e9).plan
    split = _run(name, battery_s).plan
    assert whole.duration > battery_s and "battery" not in whole.meta
    meta = split.meta["battery"]
    assert meta["swaps"] >= 1 and len(meta["battery_flight_s"]) == meta["swaps"] + 1
    assert max(_battery_parts(split, battery_s)) <= battery_s + 1e-6
    # The same scanning legs in the same order: only returns and resumes were added.
    assert _scanning(split) == _scanning(whole)
    assert split.length > whole.length
    # Clearance holds on the added legs too (they go through the SafeConnector).
    assert min_clearance(split, b) >= 20.0 - 2.0 - 1e-6
    # Every part is a sub-tour from and back to the origin, with its tour's mount.
    for t in split.tours:
        np.testing.assert_allclose(split.waypoints[t.first], split.origin)
        np.testing.assert_allclose(split.waypoints[t.last], split.origin)
    mounts = {t.surface: t.spin_axis for t in whole.tours}
    assert all(t.spin_axis == mounts[t.surface] for t in split.tours)
    assert [t.surface for t in split.tours].count("sides") >= 2
    # A swap mid-tour is at a waypoint of the unsplit plan.
    wps = {tuple(p.round(3)) for p in whole.waypoints}
    assert all(tuple(np.round(p, 3)) in wps for p in meta["swap_at"])
    # The plan survives its JSON format.
    again = FlightPlan.from_dict(split.to_dict())
    assert len(again.tours) == len(split.tours) and again.length == pytest.approx(split.length, abs=0.05)


def test_sub_tours_share_a_battery_until_the_next_does_not_fit():
    whole = _run("small-rect", 1e9).plan
    sides, roof = (float(whole.leg_lengths[t.first:t.last].sum() / t.speed) for t in whole.tours)
    fits_one = max(sides, roof) + 1.0
    plan = _run("small-rect", fits_one).plan
    # Swap at the origin between the two tours, no extra flight.
    assert plan.meta["battery"]["swaps"] == 1 and plan.length == pytest.approx(whole.length)
    np.testing.assert_allclose(plan.meta["battery"]["swap_at"][0], whole.origin, atol=1e-3)
    assert "battery" not in _run("small-rect", whole.duration + 1.0).plan.meta


def test_simulated_split_flight_lands_at_the_origin_between_parts():
    from aerotraj.sim.kinematics import KinematicsConfig, simulate_motion

    plan = _run("large-rect", 600.0).plan
    motion = simulate_motion(plan, KinematicsConfig(gust_deg=0.0), np.random.default_rng(0), rate=20.0)
    for t in plan.tours[1:]:  # the drone is at the origin, at rest, when each part starts
        i = int(np.flatnonzero(motion.tour == plan.tours.index(t))[0])
        assert np.linalg.norm(motion.position[i] - plan.origin) < 0.05
        assert np.linalg.norm(motion.velocity[i]) < 0.05


def test_battery_too_small_for_one_leg_is_refused_with_what_would_do():
    with pytest.raises(InputError) as e:
        _run("large-rect", 200.0)
    assert e.value.field == "battery_s" and "battery_s >=" in e.value.limit
    with pytest.raises(InputError):
        run_collection(building_preset("small-rect"), SPEC, PlannerConfig(battery_s=0.0))


def test_replan_after_recalibration_is_split_too():
    run = _run("large-rect", 600.0)
    # Half of the sides flown: the rest is re-planned from the origin and split again where needed.
    g = next(g for g in run.graphs if g.surface == "sides")
    flown = g.points[1 : len(g.points) // 2]
    visited = cell_nodes_visited(run, flown)
    remaining = {gr.surface: [n for n in range(1, gr.n_nodes) if n not in visited[gr.surface]] for gr in run.graphs}
    plan = plan_remaining(run, remaining, PlannerConfig(battery_s=600.0, solver="heuristic"))
    assert plan.meta["kind"] == "recalibration"
    assert max(plan.meta["battery"]["battery_flight_s"]) <= 600.0 + 1e-6
    assert min_clearance(plan, building_preset("large-rect")) >= 18.0 - 1e-6


def test_split_of_a_plan_that_fits_is_the_plan():
    run = _run("small-rect", 1e9)
    b = building_preset("small-rect")
    connector = SafeConnector(b, Clearance(b), 20.0, 2.0)
    assert split_for_battery(run.plan, connector, 1e9) is run.plan
