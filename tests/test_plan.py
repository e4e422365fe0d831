"""The flight planner: every preset plans safely, covers every face at the density, bad input is refused."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
from typer.testing import CliRunner

from aerotraj.cli import app
from aerotraj.errors import InputError
from aerotraj.lidar import preset
from aerotraj.plan.baseline import plan_rectilinear
from aerotraj.plan.clearance import face_plane, min_clearance
from aerotraj.plan.collection import PlannerConfig, analytic_coverage, plan_collection, run_collection
from aerotraj.plan.flightplan import FlightPlan
from aerotraj.plan.graph import PARALLEL_SIN
from aerotraj.plan.recon import plan_recon
from aerotraj.plan.unfold import cells_cover
from aerotraj.world.building import Building
from aerotraj.world.presets import BUILDING_PRESETS, building_preset

SPEC = preset("ouster-os1-64")
CFG = PlannerConfig()
_RUNS: dict = {}


def _run(name: str):
    if name not in _RUNS:
        _RUNS[name] = run_collection(building_preset(name), SPEC, CFG)
    return _RUNS[name]


@pytest.mark.parametrize("name", BUILDING_PRESETS)
def test_every_preset_plans_safely_with_a_fixed_mount_per_tour(name):
    b = building_preset(name)
    run = _run(name)
    plan = run.plan
    assert min_clearance(plan, b) >= CFG.distance - CFG.margin - 1e-6
    assert [t.surface for t in plan.tours] == ["sides", "roof"]
    for t in plan.tours:  # each sub-tour is a closed loop from the origin
        np.testing.assert_allclose(plan.waypoints[t.first], plan.origin)
        np.testing.assert_allclose(plan.waypoints[t.last], plan.origin)
    assert plan.tours[0].last == plan.tours[1].first and plan.tours[1].last == len(plan.waypoints) - 1
    # The mount is one per sub-tour; legs labelled parallel move inside that tour's scan plane.
    d = np.diff(plan.waypoints, axis=0)
    for leg, seg in enumerate(plan.segments):
        axis = np.asarray(plan.tour_of_leg(leg).spin_axis)
        assert seg.surface in ("transit", plan.tour_of_leg(leg).surface)
        off_plane = abs(d[leg] @ axis) / np.linalg.norm(d[leg]) > PARALLEL_SIN
        if seg.orientation == "parallel":
            assert not off_plane
        elif seg.orientation == "perpendicular":
            assert off_plane
    assert plan.tours[0].spin_axis == (0.0, 0.0, 1.0)
    assert abs(plan.tours[1].spin_axis[2]) < 1e-12 and plan.tours[1].azimuth_zero == (0.0, 0.0, -1.0)
    # Cells cover every face (the courtyards' and the U's yard walls are too close together to be flown at 20 m).
    charts = sum(len(g.charts) for g in run.graphs)
    assert charts == len(b.faces())
    for g in run.graphs:
        for k, chart in enumerate(g.charts):
            cells = [c for c in g.cells + g.unreachable if c.chart == k]
            assert cells_cover(chart, cells), (g.surface, k)
    unreachable = sum(len(g.unreachable) for g in run.graphs)
    assert (unreachable > 0) == (name in ("courtyard", "u-hipped", "courtyard-hipped"))
    # Meta carries the figures the issue asks for, and the TSP proved its tours.
    m = plan.meta
    assert m["scan_width_m"] > 0 and m["scan_length_m"] > m["scan_width_m"]
    assert m["duration_s"] == pytest.approx(plan.length / CFG.speed)
    for t in m["tours"].values():
        assert t["nodes"] == t["cells"] + 1 and t["tsp"]["gap"] <= 0.01 and t["tsp"]["stopped_by"] == "optimal"
    json.dumps(plan.to_dict())
    assert FlightPlan.from_dict(json.loads(json.dumps(plan.to_dict()))).length == pytest.approx(plan.length, abs=0.05)


@pytest.mark.parametrize("name", ["small-rect", "gabled", "l-shape", "hipped", "mansard"])
def test_every_surface_cell_gets_the_density_in_one_frame_analytically(name):
    b = building_preset(name)
    best = analytic_coverage(_run(name).plan, b.faces(), SPEC, step=0.5)
    assert len(best) > 500
    assert best.min() >= CFG.density, f"{(best < CFG.density).sum()} of {len(best)} cells below the density"


def _sim_best_density(plan, building, every: int) -> tuple[np.ndarray, int]:
    """Best single-frame count per 1 m² face cell from ray-cast frames with true poses."""
    import shapely

    from aerotraj.sim.flight import fly
    from aerotraj.world.mesh import BUILDING_LABELS

    flight = fly(building.mesh(), plan, SPEC, seed=0)
    grids = []
    for f in building.faces():
        o, B, n, poly = face_plane(f)
        lo = np.floor(np.asarray(poly.bounds[:2]))
        shape = np.ceil(np.asarray(poly.bounds[2:]) - lo).astype(int)
        I, J = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
        boxes = shapely.box(lo[0] + I, lo[1] + J, lo[0] + I + 1, lo[1] + J + 1)
        area = shapely.area(shapely.intersection(boxes, poly))
        grids.append((o, B, n, poly, lo, shape, area, np.zeros(shape)))
    frames = 0
    for k in range(0, len(flight), every):
        frame, scan = flight.simulate(k)
        frames += 1
        T = frame.pose_true
        pts = scan.points[np.isin(scan.label, BUILDING_LABELS)] @ T[:3, :3].T + T[:3, 3]
        for o, B, n, poly, lo, shape, area, best in grids:
            rel = pts - o
            on = np.abs(rel @ n) < 0.05
            uv = rel[on] @ B.T
            idx = np.floor(uv - lo).astype(int)
            ok = np.all((idx >= 0) & (idx < shape), axis=1)
            counts = np.zeros(shape)
            np.add.at(counts, (idx[ok, 0], idx[ok, 1]), 1)
            np.maximum(best, counts, out=best)
    out = []
    for o, B, n, poly, lo, shape, area, best in grids:
        keep = area >= 0.5  # cells at least half on the face; density = count / area on the face
        out.append(best[keep] / area[keep])
    return np.concatenate(out), frames


@pytest.mark.slow
@pytest.mark.parametrize("name", ["small-rect", "gabled", "l-shape"])
def test_simulated_flight_gives_every_surface_cell_the_density(name):
    b = building_preset(name)
    plan = _run(name).plan
    # Every 20th frame (2 m apart at 1 m/s): each cell's best frame is within 1 m of the one flown.
    best, frames = _sim_best_density(plan, b, every=20)
    assert frames > 30
    short = best < CFG.density
    assert not short.any(), f"{short.sum()} of {len(best)} cells below {CFG.density} (min {best.min():.1f})"


def test_parallel_penalty_trades_length_for_parallel_legs():
    b = building_preset("small-rect")
    free = plan_collection(b, SPEC, parallel_penalty=0.0)
    strict = plan_collection(b, SPEC, parallel_penalty=40.0)
    assert strict.parallel_fraction() > free.parallel_fraction() + 0.1
    assert strict.length >= free.length - 1e-6


def test_rectilinear_baseline_meets_density_but_flies_longer():
    b = building_preset("small-rect")
    base = plan_rectilinear(b, SPEC)
    assert min_clearance(base, b) >= CFG.distance - CFG.margin - 1e-6
    assert analytic_coverage(base, b.faces(), SPEC, step=0.5).min() >= CFG.density
    assert base.length > _run("small-rect").plan.length


def test_recon_lawnmower_is_high_fast_perpendicular_and_battery_limited():
    b = building_preset("l-shape")
    plan = plan_recon([b], SPEC, nominal_roof_height=b.top)
    t = plan.tours[0]
    assert t.speed == 4.0 and t.azimuth_zero == (0.0, 0.0, -1.0)
    axis = np.asarray(t.spin_axis)
    d = np.diff(plan.waypoints, axis=0)
    lines = [k for k, s in enumerate(plan.segments) if s.surface == "recon"]
    assert lines and all(s.orientation == "perpendicular" for s in (plan.segments[k] for k in lines))
    for k in lines:  # perpendicular orientation: the spin axis lies along the flight line
        assert abs(d[k] @ axis) / np.linalg.norm(d[k]) > 0.999
        assert plan.waypoints[k, 2] == pytest.approx(b.top + 60.0)
    from aerotraj.lidar import scan_footprint

    assert plan.meta["line_spacing_m"] == pytest.approx(scan_footprint(SPEC, 60.0, 1.0, "perpendicular").scan_width)
    big = np.array([[0, 0], [3000, 0], [3000, 3000], [0, 3000]], float)
    with pytest.raises(InputError) as e:
        plan_recon(big, SPEC, max_duration=1500)
    assert e.value.field == "area" and "1500" in e.value.limit and "split the area" in e.value.limit


def test_bad_input_says_which_limit_and_what_would_satisfy_it():
    b = building_preset("small-rect")
    with pytest.raises(InputError) as e:
        plan_collection(SimpleNamespace(footprint=np.array([[0, 0], [1, 0]]), name="x"), SPEC)
    assert e.value.field == "footprint" and "3 points" in e.value.limit
    with pytest.raises(InputError) as e:
        plan_collection(b, SPEC, density=0.0)
    assert e.value.field == "density" and "> 0" in e.value.limit
    with pytest.raises(InputError) as e:
        plan_collection(b, SPEC, distance=150.0)
    assert e.value.field == "distance" and "maximum range 120" in e.value.limit
    with pytest.raises(InputError) as e:
        plan_collection(b, SPEC, distance=50.0)
    assert e.value.field == "distance" and "fly at most 41.5 m" in e.value.limit
    with pytest.raises(InputError) as e:
        plan_collection(b, SPEC, tsp_budget={"kicks": 10})
    assert e.value.field == "tsp_budget" and "TspBudget" in e.value.limit
    with pytest.raises(InputError):
        Building("tiny", np.array([[0, 0], [1, 0]]), 10.0)


def test_cli_plan_writes_the_run_folder(tmp_path):
    out = tmp_path / "run"
    r = CliRunner().invoke(app, ["plan", "--building", "gabled", "--out", str(out)])
    assert r.exit_code == 0, r.output
    for f in ("plan.json", "plan.plan", "plan.waypoints", "plan.kml", "plan.geojson", "plan.csv", "config.json", "plan.png"):
        assert (out / f).stat().st_size > 0, f
    plan = FlightPlan.load(out / "plan.json")
    cfg = json.loads((out / "config.json").read_text())["planner"]
    assert plan.meta["building"] == "gabled" and plan.meta["min_clearance_m"] >= cfg["distance"] - cfg["margin"] - 1e-6
    assert cfg["density"] == 7.5
    assert cfg["tsp_budget"] == {"kicks": None, "stall": None, "bound_iterations": None, "lp_rounds": 500, "mip_rounds": None,
                                 "mip_nodes": None}  # work counts, by the tour's size where None


def test_cli_plan_recon_from_geojson(tmp_path):
    from aerotraj.geo import DEFAULT_ORIGIN

    ring = np.array([[0, 0], [200, 0], [200, 150], [0, 150], [0, 0]], float)
    lat, lon, _ = DEFAULT_ORIGIN.to_wgs84(np.column_stack([ring, np.zeros(len(ring))]))
    area = tmp_path / "area.geojson"
    area.write_text(json.dumps({"type": "Feature", "properties": {}, "geometry": {"type": "Polygon", "coordinates": [np.column_stack([lon, lat]).tolist()]}}))
    r = CliRunner().invoke(app, ["plan-recon", "--area", str(area), "--out", str(tmp_path / "recon")])
    assert r.exit_code == 0, r.output
    plan = FlightPlan.load(tmp_path / "recon" / "plan.json")
    assert plan.meta["kind"] == "recon" and plan.meta["area_m2"] == pytest.approx(200 * 150, rel=1e-3)
    assert (tmp_path / "recon" / "plan.png").exists()


@pytest.mark.parametrize(
    "args, field, hint",
    [
        (["--density", "0"], "density", "> 0"),
        (["--distance", "150"], "distance", "maximum range"),
        (["--distance", "50"], "distance", "fly at most 41.5 m"),
        (["--building", "no-such-building"], "building", "unknown building preset"),
    ],
)
def test_cli_bad_input_exits_2_with_the_limit(tmp_path, args, field, hint):
    argv = ["plan", "--building", "small-rect", "--out", str(tmp_path / "o")]
    if args[0] == "--building":
        argv[2] = args[1]
    else:
        argv += args
    r = CliRunner().invoke(app, argv)
    assert r.exit_code == 2
    assert f"error: {field}" in r.output and hint in r.output
    assert "Traceback" not in r.output


def test_cli_bad_footprint_file(tmp_path):
    bad = tmp_path / "b.geojson"
    bad.write_text(json.dumps({"type": "Feature", "properties": {"height": 10},
                               "geometry": {"type": "Polygon", "coordinates": [[[-118.28, 34.02], [-118.279, 34.02]]]}}))
    r = CliRunner().invoke(app, ["plan", "--building", str(bad), "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "at least 3" in r.output


def test_cli_plan_uses_the_lidar_presets_recommended_parameters_by_default(tmp_path, monkeypatch):
    import aerotraj.lidar as lidar_module
    from aerotraj.lidar import FlightParameters, write_recommended

    table = tmp_path / "recommended.json"
    write_recommended("ouster-os1-64", FlightParameters(2.0, 25.0, 0.0, "test"), table)
    monkeypatch.setattr(lidar_module, "RECOMMENDED_FILE", table)
    r = CliRunner().invoke(app, ["plan", "--building", "pyramidal", "--out", str(tmp_path / "a")])
    assert r.exit_code == 0, r.output
    cfg = json.loads((tmp_path / "a" / "config.json").read_text())
    assert (cfg["planner"]["speed"], cfg["planner"]["distance"]) == (2.0, 25.0) and cfg["recommended"]["source"] == "test"
    assert FlightPlan.load(tmp_path / "a" / "plan.json").tours[0].speed == 2.0
    # Given on the command line, the user's values win.
    r = CliRunner().invoke(app, ["plan", "--building", "pyramidal", "--speed", "1", "--distance", "20", "--out", str(tmp_path / "b")])
    assert r.exit_code == 0, r.output
    cfg = json.loads((tmp_path / "b" / "config.json").read_text())
    assert (cfg["planner"]["speed"], cfg["planner"]["distance"]) == (1.0, 20.0)
