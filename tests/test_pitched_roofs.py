"""Pitched roofs on L, T, U and courtyard footprints (aerotraj.world.skeleton): the solid, the faces,
the unfolding, a planned flight and recon's roof typing."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely
import trimesh

from aerotraj.errors import InputError
from aerotraj.lidar import preset
from aerotraj.plan.clearance import min_clearance
from aerotraj.plan.collection import PlannerConfig, analytic_coverage, run_collection, surface_samples
from aerotraj.plan.unfold import cells_cover, roof_spin_axis, split_faces, unfold_roof, unfold_sides
from aerotraj.recon.roof import estimate_roof
from aerotraj.world.building import Building, read_buildings
from aerotraj.world.presets import building_preset, rect

L = building_preset("l-hipped").footprint  # wings 12 m wide: 30 x 12 along x, 12 x 12 above its west end
T = building_preset("t-gabled").footprint
U = building_preset("u-hipped").footprint
HOLE = (rect(40, 40), (rect(16, 16)[::-1],))
FOOTPRINTS = {"L": (L, ()), "T": (T, ()), "U": (U, ()), "hole": HOLE}
# (shape, footprint) pairs the model takes; pyramidal needs one apex that sees every side, gabled a wing end.
KINDS = [(s, f) for s in ("hipped", "gabled", "mansard", "pyramidal", "skillion") for f in FOOTPRINTS
         if not (s == "pyramidal" and f in ("U", "hole")) and not (s == "gabled" and f == "hole")]
EAVE, H, BASE = 7.0, 4.0, 1.5


def _building(shape: str, fp: str, **kw) -> Building:
    ring, holes = FOOTPRINTS[fp]
    return Building(f"{shape}-{fp}", ring, EAVE, shape, H, base=BASE, holes=holes, **kw)


def _grid(b: Building, step: float = 0.1) -> np.ndarray:
    lo, hi = b.footprint.min(axis=0), b.footprint.max(axis=0)
    g = np.mgrid[lo[0] + step / 2 : hi[0] : step, lo[1] + step / 2 : hi[1] : step].reshape(2, -1).T
    return g[shapely.contains_xy(b.polygon, g[:, 0], g[:, 1])]


@pytest.mark.parametrize("shape,fp", KINDS, ids=[f"{s}-{f}" for s, f in KINDS])
def test_roof_is_closed_with_the_walls_and_each_face_on_its_plane(shape, fp):
    b = _building(shape, fp)
    m = b.mesh()
    tm = trimesh.Trimesh(m.vertices, m.triangles, process=False)
    assert tm.is_watertight and tm.is_winding_consistent and tm.volume > 0
    # The volume from the faces equals the roof_z integral on a grid (independent of the faces).
    g, step = _grid(b), 0.1
    assert tm.volume == pytest.approx(float(np.sum(b.roof_z(g[:, 0], g[:, 1]) - BASE)) * step**2, rel=2e-3)
    assert max(f.polygon[:, 2].max() for f in b.roof_faces()) == pytest.approx(b.top, abs=1e-9)
    plan_area = 0.0
    for f in b.roof_faces():
        n = f.normal
        for r in (f.polygon, *f.holes):
            assert np.abs((r - f.polygon[0]) @ n).max() < 1e-9  # planar
            assert np.abs(b.roof_z(r[:, 0], r[:, 1]) - r[:, 2]).max() < 1e-9
        c = shapely.Polygon(f.polygon[:, :2], [h[:, :2] for h in f.holes]).representative_point()
        z = f.polygon[0, 2] - (n[0] * (c.x - f.polygon[0, 0]) + n[1] * (c.y - f.polygon[0, 1])) / n[2]
        assert float(b.roof_z(c.x, c.y)) == pytest.approx(z, abs=1e-9)  # roof_z is the face holding the point
        plan_area += shapely.Polygon(f.polygon[:, :2], [h[:, :2] for h in f.holes]).area
    assert plan_area == pytest.approx(b.polygon.area, rel=1e-9)
    for w in b.wall_faces():
        assert abs(w.normal[2]) < 1e-12 and w.polygon[:2, 2].tolist() == [BASE, BASE]


@pytest.mark.parametrize("shape,fp", [k for k in KINDS if k[0] in ("hipped", "gabled")])
def test_sloped_faces_rise_at_one_pitch_to_the_roof_height(shape, fp):
    b = _building(shape, fp)
    depth = {"L": 6.0, "T": 5.0, "U": 6.0, "hole": 6.0}[fp]  # half the narrowest wing (the ring's width round the hole)
    for f in b.roof_faces():
        assert math.degrees(math.acos(f.normal[2])) == pytest.approx(math.degrees(math.atan(H / depth)), abs=1e-6)


def test_l_shaped_hipped_roof_has_its_hips_ridges_and_valley_where_the_skeleton_puts_them():
    b = building_preset("l-hipped")  # eave 7, roof 4: every skeleton node at 11 m
    top = {tuple(v) for f in b.roof_faces() for v in f.polygon.round(9) if v[2] > b.eave}
    # The south wing's ridge runs along y = -6 from its hip end at x = 9; the west wing's along x = -9
    # to its hip end at y = 6; they meet at (-9, -6), where the valley from the inner corner (-3, 0) ends.
    assert top == {(9.0, -6.0, 11.0), (-9.0, -6.0, 11.0), (-9.0, 6.0, 11.0)}
    edges = {frozenset(map(tuple, (f.polygon[k].round(9), f.polygon[(k + 1) % len(f.polygon)].round(9))))
             for f in b.roof_faces() for k in range(len(f.polygon))}
    corners = {tuple(v) for v in L.tolist()}  # at the eave; skeleton nodes at the top
    for hip in [((15, -12), (9, -6)), ((15, 0), (9, -6)), ((-15, -12), (-9, -6)), ((-15, 12), (-9, 6)), ((-3, 12), (-9, 6)),
                ((-3, 0), (-9, -6)), ((9, -6), (-9, -6)), ((-9, -6), (-9, 6))]:
        assert frozenset((float(x), float(y), 7.0 if (x, y) in corners else 11.0) for x, y in hip) in edges, hip
    assert b.roof_z(-9.0, -6.0) == pytest.approx(11.0) and b.roof_z(-4.0, -1.0) == pytest.approx(7.0 + 4.0 / 6.0)


def test_gables_stand_at_the_wing_ends_and_follow_the_ridge_direction():
    def gable_walls(b):
        return sorted(tuple(np.round(w.polygon[:2, :2].mean(axis=0), 6)) for w in b.wall_faces() if w.polygon[:, 2].max() > b.eave + 1e-9)

    t = building_preset("t-gabled")  # three wing ends: the bar's two and the stem's
    assert gable_walls(t) == [(-16.0, 8.0), (0.0, -13.0), (16.0, 8.0)]
    for w in t.wall_faces():
        if w.polygon[:, 2].max() > t.eave:
            assert len(w.polygon) == 5 and w.polygon[:, 2].max() == pytest.approx(t.top)
    # Ridge along x: only the wing end facing along x (the south wing's, at x = 15) stands as a gable.
    along_x = _building("gabled", "L", ridge_direction=0.0)
    assert gable_walls(along_x) == [(15.0, -6.0)]
    assert gable_walls(_building("gabled", "L")) == [(-9.0, 12.0), (15.0, -6.0)]


@pytest.mark.parametrize("kw,fp,limit", [
    (dict(roof_shape="pyramidal"), "U", "star-shaped"),
    (dict(roof_shape="pyramidal"), "hole", "courtyards"),
    (dict(roof_shape="gabled"), "hole", "no wing end"),
    (dict(roof_shape="gambrel"), "L", "convex footprint"),
])
def test_roofs_the_model_cannot_make_are_refused_naming_the_shape(kw, fp, limit):
    ring, holes = FOOTPRINTS[fp]
    with pytest.raises(InputError) as e:
        Building("x", ring, EAVE, roof_height=H, holes=holes, **kw)
    assert e.value.field == "roof_shape" and limit in e.value.limit


def test_osm_l_shaped_hipped_house_reads_as_its_roof_without_fallback(tmp_path):
    import json

    lonlat = [[-122.4 + x * 1e-5, 37.7 + y * 1e-5] for x, y in [(0, 0), (30, 0), (30, 10), (10, 10), (10, 25), (0, 25), (0, 0)]]
    p = tmp_path / "l.geojson"
    p.write_text(json.dumps({"type": "FeatureCollection", "features": [{"type": "Feature", "id": "way/1", "properties": {
        "building": "house", "height": "9", "roof:shape": "hipped", "roof:height": "3"}, "geometry": {"type": "Polygon", "coordinates": [lonlat]}}]}))
    got = read_buildings(p)
    (b,) = got.buildings
    assert got.warnings == [] and b.roof_shape == "hipped" and b.top == pytest.approx(9.0) and len(b.roof_faces()) == 6


@pytest.mark.parametrize("name", ["l-hipped", "t-gabled", "u-hipped", "courtyard-hipped"])
def test_unfolding_gives_one_chart_per_roof_face(name):
    b = building_preset(name)
    sides, roof = split_faces(b)
    charts = unfold_roof(b, roof_spin_axis(b))
    assert len(charts) == len(roof) and len(roof) + len(sides) - len(b.wall_faces()) == len(b.roof_faces())
    assert len(unfold_sides(b)) == len(sides)
    for c, f in zip(charts, roof):
        area3 = shapely.Polygon(f.polygon[:, :2], [h[:, :2] for h in f.holes]).area / f.normal[2]
        assert c.shapely().area == pytest.approx(area3, rel=1e-9)


def test_flight_on_the_l_shaped_hipped_house_covers_every_roof_face_and_keeps_the_standoff():
    spec, cfg = preset("ouster-os1-64"), PlannerConfig()
    b = building_preset("l-hipped")
    run = run_collection(b, spec, cfg)
    assert min_clearance(run.plan, b) >= cfg.distance - cfg.margin - 1e-6
    roof_graph = [g for g in run.graphs if g.surface == "roof"][0]
    assert len(roof_graph.charts) == len(b.roof_faces()) and not any(g.unreachable for g in run.graphs)
    for k, chart in enumerate(roof_graph.charts):
        assert cells_cover(chart, [c for c in roof_graph.cells if c.chart == k])
    best = analytic_coverage(run.plan, b.faces(), spec, step=0.5)
    pts, normals = surface_samples(b.faces())
    roof = normals[:, 2] > 1e-6
    assert roof.sum() > 400 and best[roof].min() >= cfg.density and best.min() >= cfg.density


@pytest.mark.parametrize("name,shape", [("l-hipped", "hipped"), ("t-gabled", "gabled"), ("u-hipped", "hipped"), ("courtyard-hipped", "hipped")])
def test_recon_names_the_roof_from_its_cells(name, shape):
    b = building_preset(name)
    g = _grid(b, 0.5)
    heights = b.roof_z(g[:, 0], g[:, 1]) - b.base + np.random.default_rng(0).normal(0.0, 0.05, len(g))
    est = estimate_roof(g, heights, b.polygon)
    assert est.shape == shape
    assert est.eave == pytest.approx(b.height, abs=0.1) and est.roof_height == pytest.approx(b.roof_height, abs=0.3)


def test_neighbourhood_scene_has_the_three_houses_with_trees_between_them():
    from aerotraj.world.presets import scene_preset
    from aerotraj.world.scene import TREE_CLEARANCE

    s = scene_preset("neighbourhood")
    assert [(b.name, b.roof_shape, b.free_faces is not None) for b in s.buildings] == [
        ("l-hipped", "hipped", True), ("t-gabled", "gabled", True), ("u-hipped", "hipped", True)]
    walls = shapely.union_all([b.polygon for b in s.buildings]).boundary
    trees = s.tree_positions
    assert all(walls.distance(shapely.Point(x, y)) - 1.25 * r >= TREE_CLEARANCE for x, y, _, r, _ in trees)
    assert any(-91 < x < -16 or 16 < x < 91 for x, y, *_ in trees if abs(y) < 15), "trees stand between the houses"
