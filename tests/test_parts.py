"""Buildings of several parts (aerotraj.world.parts): the exposed surface, the scene around them, one
collection flight that covers every part and keeps the stand-off from each, and an .osm outline with
two building:part ways, written here, planned as one building by the real `aerotraj plan`."""

from __future__ import annotations

import json
import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import trimesh
from typer.testing import CliRunner

from aerotraj.cli import app
from aerotraj.errors import InputError
from aerotraj.geo import DEFAULT_ORIGIN
from aerotraj.lidar import preset
from aerotraj.plan.clearance import face_plane, min_clearance
from aerotraj.plan.collection import PlannerConfig, run_collection
from aerotraj.plan.export import export_all
from aerotraj.plan.verify import verify_plan
from aerotraj.world.building import Building, read_buildings
from aerotraj.world.parts import PartedBuilding
from aerotraj.world.presets import building_preset, rect
from aerotraj.world.scene import make_scene

SPEC = preset("ouster-os1-64")


def _nested() -> PartedBuilding:
    """The preset's tower rising from the ground through the podium (a part overlapping another)."""
    podium, tower = building_preset("tower-on-podium").parts
    return PartedBuilding("nested", (podium, Building("tower", tower.footprint, tower.top)))


CASES = {  # name: (building, its volume)
    "tower-on-podium": (building_preset("tower-on-podium"), 30 * 20 * 8 + 12 * 12 * 22),
    "nested": (_nested(), 30 * 20 * 8 + 12 * 12 * 22),
    "gable-beside-tall": (PartedBuilding("g", (Building("a", rect(10, 10), 6.0, "gabled", 3.0, 0.0), Building("b", rect(10, 10, 10, 0), 12.0))),
                          600 + 150 + 1200),
    "tower-through-gable": (PartedBuilding("t", (Building("g", rect(20, 12), 6.0, "gabled", 4.0), Building("t", rect(4, 4), 20.0))),
                            20 * 12 * 6 + 20 * 12 * 4 / 2 + 16 * 14 - 16 * 4 * (1 - 2 / 12)),
}


@pytest.mark.parametrize("name", CASES)
def test_the_exposed_surface_is_closed_and_holds_the_parts(name):
    b, volume = CASES[name]
    m = b.mesh()
    tm = trimesh.Trimesh(m.vertices, m.triangles, process=False)
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume == pytest.approx(volume, rel=1e-9)
    for f in b.faces():  # each face has air just outside it and a part just inside
        o, B, n, poly = face_plane(f)
        c = o + np.asarray(poly.representative_point().coords[0]) @ B
        assert not b.contains(c + 0.05 * n, margin=0.0)[0] and b.contains(c - 0.05 * n, margin=0.0)[0], (name, f.kind)
    assert sum(len(fs) for fs in b.part_faces()) == len(b.faces())


def test_the_podium_roof_is_cut_by_the_tower_and_the_tower_wall_by_the_podium():
    b = building_preset("tower-on-podium")
    podium_faces, tower_faces = b.part_faces()
    (roof,) = [f for f in podium_faces if f.kind == "roof"]
    assert len(roof.holes) == 1 and np.allclose(sorted(map(tuple, roof.holes[0][:, :2])), sorted(map(tuple, b.parts[1].footprint)))
    assert all(f.polygon[:, 2].min() == 8.0 for f in tower_faces if f.kind == "wall") and len(tower_faces) == 5
    assert (b.base, b.top, b.roof_shape, len(b.faces())) == (0.0, 30.0, "flat", 10)
    walls = [f for f in _nested().part_faces()[1] if f.kind == "wall"]
    assert len(walls) == 4 and all(f.polygon[:, 2].min() == 8.0 for f in walls)  # below the podium's roof: inside it
    with pytest.raises(InputError) as e:
        PartedBuilding("apart", (Building("a", rect(10, 10), 5.0), Building("b", rect(10, 10, 30, 0), 5.0)))
    assert e.value.field == "parts" and "must touch or overlap" in e.value.limit


def test_a_building_answers_as_a_building_of_one_part():
    """What callers ask a PartedBuilding, a Building answers as its only part."""
    b = building_preset("hipped")
    assert b.parts == (b,) and b.part_faces() == [b.faces()] and b.undersides() == []
    assert b.to_geojson_features(DEFAULT_ORIGIN) == [b.to_geojson_feature(DEFAULT_ORIGIN)]
    m = b.map_parts(lambda p: p.moved(3.0, -2.0))
    assert np.array_equal(m.footprint, b.footprint + [3.0, -2.0]) and (m.name, m.roof_shape, m.top, m.ridge) == (b.name, b.roof_shape, b.top, b.ridge)
    t = building_preset("tower-on-podium")
    mt = t.moved(3.0, -2.0)
    assert isinstance(mt, PartedBuilding) and mt.name == t.name and len(mt.parts) == 2
    assert all(np.array_equal(q.footprint, p.footprint + [3.0, -2.0]) and q.base == p.base for p, q in zip(t.parts, mt.parts))


def test_the_scene_shows_only_the_exposed_surface():
    import open3d as o3d
    import shapely

    b = _nested()
    scene = make_scene([b], "nested", terrain=False, trees=False)
    tower = b.parts[1].polygon
    pts = scene.truth_points(1.0)
    near = shapely.contains_xy(tower.buffer(0.4), pts[:, 0], pts[:, 1])
    assert near.any() and not np.any(near & (pts[:, 2] < 8.0 - 1e-6))  # nothing of the tower inside the podium
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    assert not any(b.contains(bx.center + (corners * bx.half) @ bx.axes).any() for bx in scene.boxes)
    # Rays: down onto the tower (its roof, or clutter on it), level into the podium and into the tower.
    rc = o3d.t.geometry.RaycastingScene()
    m = scene.mesh()
    rc.add_triangles(o3d.core.Tensor(m.vertices.astype(np.float32)), o3d.core.Tensor(m.triangles.astype(np.uint32)))
    rays = np.array([[6, 2, 100, 0, 0, -1], [-40, -5, 4, 1, 0, 0], [-40, 2, 20, 1, 0, 0]], np.float32)
    t = rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    assert 100 - 30 - 2.5 <= t[0] <= 100 - 30 and 25 - 0.4 <= t[1] <= 25 and 40 - 0.4 <= t[2] <= 40


def test_the_tower_on_podium_is_one_flight_covering_every_part(tmp_path):
    b = building_preset("tower-on-podium")
    cfg = PlannerConfig(margin=1.0)  # the goal: never closer than the distance less 1 m
    run = run_collection(b, SPEC, cfg)
    plan = run.plan
    assert [t.surface for t in plan.tours] == ["sides", "roof"] and plan.meta["planning_s"] < 3.0
    got = verify_plan(plan, b, SPEC, cfg.density)
    assert got["min_clearance_m"] >= cfg.distance - cfg.margin - 1e-6
    assert got["coverage"]["below_density"] == 0 and got["coverage"]["cells"] > 2000
    assert [p["name"] for p in got["parts"]] == ["podium", "tower"]
    for p, part in zip(got["parts"], b.parts):
        assert p["below_density"] == 0 and p["cells"] > 0
        assert p["min_clearance_m"] >= cfg.distance - cfg.margin - 1e-3 and min_clearance(plan, part) == pytest.approx(p["min_clearance_m"], abs=1e-3)
    # The roof tour scans both roofs, the sides tour both parts' walls; no cell is out of reach.
    assert {len(g.charts) for g in run.graphs} == {8, 2} and not any(g.unreachable for g in run.graphs)
    files = export_all(plan, tmp_path, DEFAULT_ORIGIN)
    qgc = json.loads(files["qgc"].read_text())["mission"]["items"]
    assert sum(i["command"] == 16 for i in qgc) == len(plan.waypoints)
    ET.parse(files["kml"])
    assert len(json.loads(files["geojson"].read_text())["features"]) >= 1


def _osm(tmp_path):
    """An .osm file as JOSM saves it: a `building` outline 30 x 20 m holding two `building:part`
    ways, a podium (its outline's nodes) and a 12 x 12 m tower on it from 8 to 30 m."""
    lat0, lon0 = 47.3769, 8.5417
    per_m = (1 / 111_200.0, 1 / (111_320.0 * math.cos(math.radians(lat0))))
    xy = {1: (-15, -10), 2: (15, -10), 3: (15, 10), 4: (-15, 10), 5: (0, -4), 6: (12, -4), 7: (12, 8), 8: (0, 8)}
    nodes = "".join(f"  <node id='{k}' version='1' lat='{lat0 + y * per_m[0]:.9f}' lon='{lon0 + x * per_m[1]:.9f}' />\n" for k, (x, y) in xy.items())
    tag = lambda tags: "".join(f"    <tag k='{k}' v='{v}' />\n" for k, v in tags.items())  # noqa: E731
    way = lambda i, refs, tags: (f"  <way id='{i}' version='1'>\n" + "".join(f"    <nd ref='{r}' />\n" for r in refs)  # noqa: E731
                                 + tag(tags) + "  </way>\n")
    text = ("<?xml version='1.0' encoding='UTF-8'?>\n<osm version='0.6' generator='JOSM'>\n" + nodes
            + way(10, [1, 2, 3, 4, 1], {"building": "office", "height": "30", "name": "Tower block"})
            + way(11, [1, 2, 3, 4, 1], {"building:part": "yes", "height": "8", "name": "podium"})
            + way(12, [5, 6, 7, 8, 5], {"building:part": "yes", "min_height": "8", "height": "30", "name": "tower"}) + "</osm>\n")
    path = tmp_path / "tower.osm"
    path.write_text(text)
    return path


def test_an_osm_outline_with_two_parts_plans_as_one_building(tmp_path, monkeypatch):
    monkeypatch.setattr("aerotraj.plan.figures.plot_collection", lambda run, building, path: path.write_bytes(b""))
    path = _osm(tmp_path)
    (b,), frame = read_buildings(path)
    assert isinstance(b, PartedBuilding) and (b.name, b.osm_id) == ("Tower block", "way/10")
    assert [(p.osm_id, p.base, p.top) for p in b.parts] == [("way/11", 0.0, 8.0), ("way/12", 8.0, 30.0)]
    out = tmp_path / "run"
    r = CliRunner().invoke(app, ["plan", "--building", str(path), "--margin", "1", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert r.output.startswith("Tower block: ") and "  part tower (way/12): 8-30 m, flat, 5 faces, clearance 19." in r.output
    meta = json.loads((out / "plan.json").read_text())["meta"]
    assert meta["building"] == "Tower block" and meta["coverage"]["below_density"] == 0 and meta["min_clearance_m"] >= 19.0
    assert [(p["id"], p["below_density"]) for p in meta["parts"]] == [("way/11", 0), ("way/12", 0)]
    assert "warning" not in r.output.replace("warning: way/10: an outline of 2 building:parts", "")
    # Each part a flight of its own: each planned among the other (aerotraj.world.neighbours), keeping the stand-off from it too.
    r = CliRunner().invoke(app, ["plan", "--building", str(path), "--each-part", "--out", str(tmp_path / "each")])
    assert r.exit_code == 0, r.output
    rows = json.loads((tmp_path / "each" / "summary.json").read_text())["buildings"]
    assert [row["id"] for row in rows] == ["way/11", "way/12"] and all(row["clearance_from_others_m"] >= 18.0 for row in rows)


def test_geojson_round_trip_and_parts_that_do_not_touch(tmp_path):
    b = building_preset("tower-on-podium")
    path = tmp_path / "b.geojson"
    path.write_text(json.dumps({"type": "FeatureCollection", "features": b.to_geojson_features(DEFAULT_ORIGIN)}))
    (c,), _ = read_buildings(path, DEFAULT_ORIGIN)
    assert isinstance(c, PartedBuilding) and c.name == b.name and [p.name for p in c.parts] == ["podium", "tower"]
    for p, q in zip(b.parts, c.parts):
        assert np.allclose(p.footprint, q.footprint, atol=1e-6) and (q.base, q.top) == pytest.approx((p.base, p.top), abs=1e-6)
    # An outline whose parts fall apart (a drawing gap narrower than osmrest.MIN_WIDTH between them): a building per group, and a warning.
    apart = {"type": "FeatureCollection", "features": [
        Building("outline", rect(40, 10), 5.0).to_geojson_feature(DEFAULT_ORIGIN),
        Building("west", rect(19.8, 10, -10.1, 0), 5.0, part_of="").to_geojson_feature(DEFAULT_ORIGIN),
        Building("east", rect(19.8, 10, 10.1, 0), 7.0, part_of="").to_geojson_feature(DEFAULT_ORIGIN)]}
    got = read_buildings(apart, DEFAULT_ORIGIN)
    assert [x.name for x in got.buildings] == ["outline #1", "outline #2"]
    assert any("its parts' footprints make 2 separate groups" in w for w in got.warnings)


def _turned(b: PartedBuilding, angle: float, dx: float, dy: float) -> PartedBuilding:
    R = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    return PartedBuilding(b.name, tuple(Building(p.name, p.footprint @ R.T + [dx, dy], p.height, p.roof_shape, p.roof_height,
                                                 None if p.ridge_direction is None else p.ridge_direction + angle, p.base)
                                        for p in b.parts))


def test_recon_finds_a_tiered_roof_as_its_parts(tmp_path):
    """A stitched cloud seen from above (recon_cloud): the tower on its podium, turned off the recon
    grid, is found as two parts, the tower standing on the podium; a tall block beside a low gabled
    house as two parts side by side; each part's height within 0.2 m and outline within 0.3 m."""
    from aerotraj.eval.bench_recon import match, synthetic_cloud
    from aerotraj.model.cityjson import write_cityjson
    from aerotraj.model.lod2 import lod2_models
    from aerotraj.recon.metrics import boundary_scores
    from aerotraj.recon.pipeline import recon_cloud, write_geojson

    tower = _turned(building_preset("tower-on-podium"), 0.7, 0.21, -0.4)
    beside = CASES["gable-beside-tall"][0]
    for truth, bases in ((tower, [0.0, 8.0]), (beside, [0.0, 0.0])):
        res = recon_cloud(synthetic_cloud([truth], seed=1))
        (found,) = res.buildings
        assert isinstance(found, PartedBuilding) and len(found.parts) == 2, found
        for p, t, base in zip(found.parts, truth.parts, bases):
            s = boundary_scores([p.polygon], [t.polygon])
            assert s["accuracy"] <= 0.3 and s["completeness"] <= 0.3, (truth.name, p.name, s)
            assert abs(p.base - base) <= 0.2 and abs(p.top - t.top) <= 0.2 and p.roof_shape == t.roof_shape, (truth.name, p)
        assert all(m["accuracy"] <= 0.3 for m in match([found], [truth])), truth.name  # the bench's matching: each part to its own
    path = write_geojson(res, tmp_path / "buildings.geojson", DEFAULT_ORIGIN)
    (back,), _ = read_buildings(path, DEFAULT_ORIGIN)
    assert isinstance(back, PartedBuilding) and [p.top for p in back.parts] == pytest.approx([p.top for p in found.parts], abs=1e-6)
    # As `aerotraj recon` writes it to CityJSON: a Building and its BuildingParts (tests/test_cityjson.py reads them with cjio).
    city = json.loads(write_cityjson(tmp_path / "b.city.json", lod2_models(found), DEFAULT_ORIGIN).read_text())["CityObjects"]
    assert city[found.name]["children"] == [f"{found.name}/{p.name}" for p in found.parts]
    assert [city[i]["type"] for i in city[found.name]["children"]] == ["BuildingPart"] * 2


def test_podium_roof_no_frame_saw_behind_the_tower_is_podium_and_seen_ground_a_notch():
    """Recon (`recon.tiers`): the podium roof and the ground beyond it hidden behind the tower (no
    point there) are taken in as podium, its outline the truth's within 0.3 m; the same podium with
    a real notch there, its ground seen, keeps the notch."""
    from aerotraj.eval.bench_recon import synthetic_cloud
    from aerotraj.recon.metrics import boundary_scores
    from aerotraj.recon.pipeline import recon_cloud

    tower = Building("tower", rect(12, 10, 0, 1), 22.0, base=8.0)
    whole = PartedBuilding("whole", (Building("podium", rect(40, 30), 8.0), tower))
    notched = PartedBuilding("notched", (Building("podium", [[-20, -15], [20, -15], [20, 15], [5, 15], [5, 6], [-5, 6], [-5, 15], [-20, 15]], 8.0),
                                         tower))
    pts = synthetic_cloud([whole], seed=2)
    behind = (np.abs(pts[:, 0]) < 5) & (pts[:, 1] > 6.3) & (pts[:, 1] < 18)
    for truth, cloud in ((whole, pts[~behind]), (notched, synthetic_cloud([notched], seed=2))):
        (found,) = recon_cloud(cloud).buildings
        assert isinstance(found, PartedBuilding) and len(found.parts) == 2, truth.name
        s = boundary_scores([found.parts[0].polygon], [truth.parts[0].polygon])
        assert s["accuracy"] <= 0.3 and s["completeness"] <= 0.3, (truth.name, s)


@pytest.mark.slow
def test_recon_flight_over_the_tower_on_podium():
    """The paper's recon flight over the preset scene (every 10th frame, true poses): two parts, the
    tower on the podium, heights within 0.2 m, outlines within 0.3 m (the strip of podium roof that
    the tower hides from the flight line taken in)."""
    from conftest import recon_flight

    from aerotraj.recon.metrics import boundary_scores
    from aerotraj.recon.pipeline import ReconConfig
    from aerotraj.world.presets import scene_preset

    scene = scene_preset("tower-on-podium")
    (truth,) = scene.buildings
    res, _ = recon_flight(scene, every=10, config=ReconConfig(position="true"))
    (found,) = res.buildings
    assert isinstance(found, PartedBuilding) and len(found.parts) == 2
    for p, t in zip(found.parts, truth.parts):
        s = boundary_scores([p.polygon], [t.polygon])
        assert s["accuracy"] <= 0.3 and s["completeness"] <= 0.3, (p.name, s)
        assert abs(p.base - t.base) <= 0.2 and abs(p.top - t.top) <= 0.2, p
