"""Input limits (aerotraj.limits) and swapped coordinates (aerotraj.geo): every reader and `plan`
refuse what would plan for minutes or in the wrong place, with the field, the value and the limit,
and the CLI says so in one line with exit code 2."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from aerotraj.cli import app
from aerotraj.commands import parse_origin
from aerotraj.errors import InputError
from aerotraj.geo import LocalFrame
from aerotraj.lidar import preset
from aerotraj.limits import MAX_FACE_CELLS, MAX_TOUR_CELLS
from aerotraj.plan.collection import PlannerConfig, mesh_stage, plan_collection, run_collection
from aerotraj.plan.effort import estimate_cells
from aerotraj.plan.recon import plan_recon
from aerotraj.plan.unfold import roof_spin_axis, unfold_roof, unfold_sides
from aerotraj.world.building import Building, load_buildings, read_buildings
from aerotraj.world.presets import BUILDING_PRESETS, building_preset

SPEC = preset("ouster-os1-64")
ZURICH = LocalFrame(47.3769, 8.5417)
PARIS = LocalFrame(48.8584, 2.2945)


def _lonlat(frame: LocalFrame, xy) -> list[list[float]]:
    """A closed GeoJSON ring ([lon, lat]) of ENU points around `frame`'s origin."""
    xy = np.asarray(xy, float)
    lat, lon, _ = frame.to_wgs84(np.column_stack([xy, np.zeros(len(xy))]))
    ring = np.column_stack([lon, lat]).tolist()
    return ring + ring[:1]


def _rect(w: float, h: float, yaw: float = 0.5) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]]) @ np.array([[c, s], [-s, c]])


def _file(tmp_path, *rings, name="b.geojson", **props) -> str:
    feats = [{"type": "Feature", "properties": {"building": "yes", "height": 12, **props},
              "geometry": {"type": "Polygon", "coordinates": [r]}} for r in rings]
    path = tmp_path / name
    path.write_text(json.dumps({"type": "FeatureCollection", "features": feats}))
    return str(path)


def _osm(tmp_path, ring, height=12) -> str:
    nodes = "".join(f"<node id='{k + 1}' lat='{lat}' lon='{lon}'/>" for k, (lon, lat) in enumerate(ring[:-1]))
    refs = "".join(f"<nd ref='{k + 1}'/>" for k in range(len(ring) - 1)) + "<nd ref='1'/>"
    path = tmp_path / "b.osm"
    path.write_text(f"<osm version='0.6'>{nodes}<way id='7'>{refs}<tag k='building' v='yes'/>"
                    f"<tag k='height' v='{height}'/></way></osm>")
    return str(path)


def _refused(argv, *words):
    r = CliRunner().invoke(app, argv)
    assert r.exit_code == 2, r.output
    assert r.output.startswith("error: ") and "Traceback" not in r.output
    for w in words:
        assert w in r.output, (w, r.output)
    return r.output


@pytest.mark.parametrize("size", [1000.0, 10_000.0])
def test_a_footprint_of_a_kilometre_or_ten_is_refused_by_every_reader(size, tmp_path):
    gj = _file(tmp_path, _lonlat(ZURICH, _rect(size, size * 0.6)))
    with pytest.raises(InputError) as e:
        read_buildings(gj)
    assert e.value.field == "features[0].geometry.coordinates" and "m across" in e.value.value and "500 m" in e.value.limit
    with pytest.raises(InputError) as e:
        read_buildings(_osm(tmp_path, _lonlat(ZURICH, _rect(size, size * 0.6))))
    assert "500 m" in e.value.limit
    with pytest.raises(InputError) as e:  # a Building made in Python: the planner checks it too
        plan_collection(Building("big", _rect(size, 20.0), 10.0), SPEC)
    assert e.value.field == "footprint" and "500 m" in e.value.limit
    _refused(["plan", "--building", gj, "--out", str(tmp_path / "run")], "features[0].geometry.coordinates", "500 m across")
    _refused(["demo", "--scene", gj, "--no-recon", "--out", str(tmp_path / "demo")], "500 m across")
    _refused(["simulate", "--scene", gj, "--plan", str(tmp_path / "none.json"), "--out", str(tmp_path / "sim")], "500 m across")


def test_a_height_of_a_million_metres_is_refused(tmp_path):
    gj = _file(tmp_path, _lonlat(ZURICH, _rect(30, 20)), height=1e6)
    with pytest.raises(InputError) as e:
        read_buildings(gj)
    assert e.value.field == "features[0].properties.height" and e.value.value == 1e6 and "850 m" in e.value.limit
    with pytest.raises(InputError) as e:
        read_buildings(_osm(tmp_path, _lonlat(ZURICH, _rect(30, 20)), height=1e6))
    assert e.value.field == "way/7 height" and "850 m" in e.value.limit
    with pytest.raises(InputError) as e:
        plan_collection(Building("tall", _rect(30, 20), 1e6), SPEC)
    assert e.value.field == "height"
    _refused(["plan", "--building", gj, "--out", str(tmp_path / "run")], "error: features[0].properties.height = 1000000.0", "850 m")
    # The tallest building (828 m) is read; a nominal roof height of 1e6 m is not planned over.
    burj = _file(tmp_path, _lonlat(ZURICH, _rect(60, 60)), name="burj.geojson", height=828)
    assert read_buildings(burj).buildings[0].top == 828
    _refused(["plan-recon", "--area", burj, "--roof-height", "1e6", "--out", str(tmp_path / "recon")], "nominal_roof_height", "850 m")


def test_too_many_vertices_are_refused(tmp_path):
    a = np.linspace(0, 2 * math.pi, 2001, endpoint=False)
    gj = _file(tmp_path, _lonlat(ZURICH, np.column_stack([50 * np.cos(a), 50 * np.sin(a)])))
    with pytest.raises(InputError) as e:
        read_buildings(gj)
    assert e.value.value == "2001 vertices" and "at most 2000" in e.value.limit
    _refused(["plan", "--building", gj, "--out", str(tmp_path / "run")], "2001 vertices", "at most 2000")


def test_a_recon_area_beyond_the_limit_is_refused():
    area = _rect(3000.0, 1000.0, 0.0)
    with pytest.raises(InputError) as e:
        plan_recon(area, SPEC, max_duration=1e6)  # a battery that lasts: the extent still refuses it
    assert e.value.field == "area" and "2000 m" in e.value.limit


def test_a_european_building_given_as_lat_lon_is_caught(tmp_path):
    ring = _lonlat(PARIS, _rect(40, 25))
    assert len(read_buildings(_file(tmp_path, ring, name="ok.geojson")).buildings) == 1
    swapped = [[lat, lon] for lon, lat in ring]  # both within +-90: only the sheared corners tell
    gj = _file(tmp_path, swapped, name="swapped.geojson")
    with pytest.raises(InputError) as e:
        read_buildings(gj)
    assert e.value.field == "geojson" and "[lat, lon]" in e.value.limit and "swap" in e.value.limit
    _refused(["plan", "--building", gj, "--out", str(tmp_path / "run")], "look like [lat, lon]")
    # One feature swapped among correct ones: it lies far away, and next to them swapped back.
    mixed = _file(tmp_path, ring, [[lat, lon] for lon, lat in _lonlat(PARIS, _rect(30, 20, 0.0) + 80)], name="mixed.geojson")
    with pytest.raises(InputError) as e:
        read_buildings(mixed)
    assert e.value.field.startswith("features[1].geometry.coordinates[0]") and "[lat, lon]" in e.value.limit
    # Read in a given frame (a flight's origin): far from it, and near it swapped.
    with pytest.raises(InputError) as e:
        load_buildings(_file(tmp_path, [[lat, lon] for lon, lat in _lonlat(PARIS, _rect(30, 20, 0.0))], name="truth.geojson"), PARIS)
    assert "km from the mission origin" in e.value.value and "[lat, lon]" in e.value.limit


def test_a_latitude_beyond_90_is_named_as_swapped(tmp_path):
    la = LocalFrame(34.0205, -118.2856)
    gj = _file(tmp_path, [[lat, lon] for lon, lat in _lonlat(la, _rect(30, 20))])
    with pytest.raises(InputError) as e:
        read_buildings(gj)
    assert "lat in [-90, 90]" in e.value.limit and "look like [lat, lon]" in e.value.limit
    with pytest.raises(InputError) as e:
        parse_origin("-118.2856,34.0205,60")
    assert e.value.field == "origin" and "LON,LAT" in e.value.limit
    assert parse_origin("34.0205,-118.2856,60") == [34.0205, -118.2856, 60.0]


def test_the_cell_estimate_is_what_the_mesh_makes():
    for name in BUILDING_PRESETS:
        b = building_preset(name)
        est = estimate_cells(b, SPEC, PlannerConfig())
        axis = roof_spin_axis(b)
        real = {"sides": len(mesh_stage(unfold_sides(b), np.array([0.0, 0, 1]), SPEC, PlannerConfig())[0]),
                "roof": len(mesh_stage(unfold_roof(b, axis), axis, SPEC, PlannerConfig())[0])}
        for tour in real:
            assert abs(est[tour] - real[tour]) <= 0.25 * real[tour], (name, est, real)


def test_plan_refuses_a_tour_beyond_the_effort_limit_unless_forced(tmp_path, monkeypatch):
    tower = Building("tower", _rect(300, 200), 300.0)  # within the footprint and height limits
    cells = estimate_cells(tower, SPEC, PlannerConfig())
    assert cells["sides"] > MAX_TOUR_CELLS
    with pytest.raises(InputError) as e:
        run_collection(tower, SPEC, PlannerConfig())
    assert e.value.field == "building" and f"{cells['sides']} cells in the sides tour" in e.value.value
    assert "--force" in e.value.limit and "--density" in e.value.limit
    gj = _file(tmp_path, _lonlat(ZURICH, _rect(300, 200)), height=300)
    _refused(["plan", "--building", gj, "--out", str(tmp_path / "run")], "cells in the sides tour", f"max_cells = {MAX_TOUR_CELLS}")
    with pytest.raises(InputError) as e:  # the limit is the config's
        run_collection(building_preset("small-rect"), SPEC, PlannerConfig(max_cells=10))
    assert "max_cells = 10" in e.value.limit
    # A finely drawn round building: few cells, but each is connected against 200 walls.
    a = np.linspace(0, 2 * math.pi, 200, endpoint=False)
    with pytest.raises(InputError) as e:
        run_collection(Building("gasometer", np.column_stack([60 * np.cos(a), 60 * np.sin(a)]), 15.0), SPEC, PlannerConfig())
    assert "201 faces" in e.value.value and f"max_face_cells = {MAX_FACE_CELLS}" in e.value.limit and "fewer, longer sides" in e.value.limit
    # --force lifts it (shown on a small building: the limit is saved as none); a big tour's size is
    # shown before it is routed (here every tour's).
    import aerotraj.commands.plan as plan_command

    monkeypatch.setattr(plan_command, "PROGRESS_CELLS", 0)
    r = CliRunner().invoke(app, ["plan", "--building", "small-rect", "--force", "--out", str(tmp_path / "forced")])
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "forced" / "config.json").read_text())["planner"]["max_cells"] is None
    assert "small-rect sides: 24 cells" in r.output and "solving the route" in r.output
