"""A real OpenStreetMap block (tests/data/helsinki-block.*, central Helsinki, © OpenStreetMap
contributors, ODbL): the .osm XML and the overpass-turbo GeoJSON give the same buildings, an
outline that its building:part covers only in part keeps its rest, and buildings of it plan among
the others with the stand-off held (>= distance - 1 m from every surface, theirs too) and every cell
a viewpoint at the stand-off reaches at the target density, as `aerotraj bench plan --building FILE`
reports them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from aerotraj.eval.bench_plan import bench_file
from aerotraj.world.building import read_buildings

DATA = Path(__file__).parent / "data"
OSM, GEOJSON = DATA / "helsinki-block.osm", DATA / "helsinki-block.geojson"


def test_the_osm_xml_and_the_overpass_geojson_give_the_same_buildings():
    xml, gj = read_buildings(OSM), read_buildings(GEOJSON)
    assert (xml.frame.lat0, xml.frame.lon0) == pytest.approx((gj.frame.lat0, gj.frame.lon0), abs=1e-9)
    assert len(xml.buildings) == len(gj.buildings) == 9
    for a, b in zip(xml.buildings, gj.buildings):
        assert (a.osm_id, a.name, len(a.parts)) == (b.osm_id, b.name, len(b.parts))
        for p, q in zip(a.parts, b.parts):
            assert (p.base, p.top, p.roof_shape) == (q.base, q.top, q.roof_shape)
            assert np.allclose(p.footprint, q.footprint, atol=1e-6)
    assert all(b.top == 18.0 for b in xml.buildings)  # every way is tagged height=18
    bridges = [b for b in xml.buildings if b.base == 16.0]  # building=roof, min_height=16: bridges over the street
    assert [b.osm_id for b in bridges] == ["way/396370569", "way/396371418", "way/396371905"]


def test_an_outline_covered_by_its_part_only_in_part_keeps_its_rest():
    """UPM's office outline (0-18 m) holds one building:part, a 10-18 m bridge across it: the rest
    of the outline is read with the outline's tags, not lost."""
    got = read_buildings(GEOJSON, select=["UPM"])
    (upm,) = got.buildings
    assert upm.osm_id == "way/224479206" and len(upm.parts) == 3
    bridge = [p for p in upm.parts if p.osm_id == "way/396370139"]
    rest = [p for p in upm.parts if p.osm_id == "way/224479206"]
    assert [(p.base, p.top) for p in bridge] == [(10.0, 18.0)] and all((p.base, p.top) == (0.0, 18.0) for p in rest)
    assert sum(p.polygon.area for p in upm.parts) == pytest.approx(upm.polygon.area, rel=1e-3) and upm.polygon.area > 3000
    assert any("leave 2835 m² of it uncovered" in w for w in got.warnings)


def test_buildings_of_the_block_plan_clear_of_the_block_and_covered_where_reachable():
    """An apartment block and a bridge of the file, planned as `aerotraj plan --margin 1` plans them
    (the goal's distance - 1 m), each among the file's other buildings: clear of its own parts and
    of every neighbour, every cell at the density but those no viewpoint at the stand-off reaches
    (the apartment block's walls across streets narrower than twice the stand-off), said as such."""
    r = bench_file(str(OSM), margin=1.0, select=["way/396371524", "way/396370569"])
    assert [b["id"] for b in r["buildings"]] == ["way/396371524", "way/396370569"]
    need = r["planner"]["distance"] - 1.0
    for b in r["buildings"]:
        assert b["neighbours"] >= 5 and b["clear"] and b["min_clearance_m"] >= need and b["own_clearance_m"] >= need
        assert b["reachable_covered"] and b["below_density"] == b["out_of_reach"]
    flat = r["buildings"][0]
    assert flat["out_of_reach"] > 0 and not flat["covered"]
    assert r["summary"]["all_clear"] and r["summary"]["all_reachable_covered"]


def test_a_neighbour_hides_the_faces_it_covers_and_is_kept_clear_of():
    """A bridge (building=roof at 16-18 m) spans the street between two blocks: its end walls, against
    the blocks' walls, are no surface to scan; the clearance knows the blocks' surfaces; a point under
    UPM's bridge part is as near as the part's underside (10 m up), not only the walls."""
    from aerotraj.plan.clearance import Clearance
    from aerotraj.world.neighbours import Among, among

    got = read_buildings(OSM)
    by_id = {b.osm_id: b for b in got.buildings}
    bridge = by_id["way/396370569"]
    a = among(bridge, got.buildings, 20.0)
    assert isinstance(a, Among) and {n.osm_id for n in a.neighbours} >= {"way/396371525", "way/224479206"}
    assert len(a.faces()) == len(bridge.faces()) - 2 and a.roof_faces() == bridge.roof_faces()
    assert sum(f.kind == "wall" for f in a.faces()) == sum(f.kind == "wall" for f in bridge.faces()) - 2
    assert among(bridge, [bridge], 20.0) is bridge  # nobody else near: the building itself
    # The clearance from the bridge alone and among the blocks, on a wall of a block it rests on.
    fp = np.asarray(by_id["way/396371525"].footprint)
    corner = np.r_[fp[np.argmax(np.linalg.norm(fp - np.asarray(bridge.footprint).mean(axis=0), axis=1))], 5.0]
    assert Clearance(a).distance(corner)[0] < 1e-3 and Clearance(bridge).distance(corner)[0] > 20.0
    upm = by_id["way/224479206"]
    import shapely
    from shapely.ops import polylabel

    (under,) = upm.undersides()
    below = np.r_[np.asarray(polylabel(shapely.Polygon(under.polygon[:, :2])).coords)[0], 9.0]  # 1 m under it
    from aerotraj.model.lod2 import surface_distances

    assert Clearance(upm).distance(below)[0] == pytest.approx(1.0, abs=1e-3) and surface_distances(below[None], upm.faces())[0] > 2.0


@pytest.mark.slow
def test_upm_plans_clear_of_its_bridge_part_and_its_neighbours():
    """UPM (an office outline with a bridge part at 10-18 m over an open passage): planned among the
    block, clear of everything at distance - 1 m, every cell it can reach covered."""
    r = bench_file(str(OSM), margin=1.0, select=["UPM"])
    (b,) = r["buildings"]
    assert b["parts"] == 3 and b["clear"] and b["reachable_covered"] and b["out_of_reach"] > 0


def test_a_building_without_height_or_levels_is_refused_by_name_or_read_at_a_default_height(tmp_path):
    """Most outlines of the Helsinki extract carry neither height nor building:levels: the reader
    names the way and the way out, and `default_height` (plan's --default-height) reads them at it,
    a warning naming each."""
    from aerotraj.errors import InputError

    text = OSM.read_text()
    start = text.index('<way id="396371524"')
    end = text.index("</way>", start)
    way = text[start:end].replace('  <tag k="building:levels" v="6"/>\n', "").replace('  <tag k="height" v="18"/>\n', "")
    path = tmp_path / "no-height.osm"
    path.write_text(text[:start] + way + text[end:])
    with pytest.raises(InputError, match=r"way/396371524 height.*is missing.*--default-height"):
        read_buildings(path)
    got = read_buildings(path, default_height=12.0)
    (b,) = [b for b in got.buildings if b.osm_id == "way/396371524"]
    assert (b.base, b.top) == (0.0, 12.0) and all(o.top == 18.0 for o in got.buildings if o is not b and o.parts == (o,))
    assert [w for w in got.warnings if "default height" in w] == [
        "way/396371524: neither height nor building:levels: read at the default height 12 m (--default-height)"]
    with pytest.raises(InputError, match="default_height = -1.0"):
        read_buildings(path, default_height=-1.0)
    # aerotraj plan says the same before it plans anything.
    from typer.testing import CliRunner

    from aerotraj.cli import app

    r = CliRunner().invoke(app, ["plan", "--building", str(path), "--out", str(tmp_path / "run")])
    assert r.exit_code != 0 and "way/396371524 height" in r.output and "--default-height" in r.output
    # and so does aerotraj demo --scene, which takes the same --default-height for the world it builds
    r = CliRunner().invoke(app, ["demo", "--scene", str(path), "--out", str(tmp_path / "demo")])
    assert r.exit_code != 0 and "way/396371524 height" in r.output and "--default-height" in r.output
    from aerotraj.world.scene import scene_from_geojson

    warnings: list[str] = []
    scene = scene_from_geojson(path, default_height=12.0, warnings=warnings)
    assert sorted(b.top for b in scene.buildings if b.osm_id == "way/396371524") == [12.0]
    assert any("default height 12 m" in w for w in warnings)
