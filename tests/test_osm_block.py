"""A real OpenStreetMap block (tests/data/helsinki-block.*, central Helsinki, © OpenStreetMap
contributors, ODbL): the .osm XML and the overpass-turbo GeoJSON give the same buildings, an
outline that its building:part covers only in part keeps its rest, and buildings of it plan with
the stand-off held (>= distance - 1 m from every surface) and every cell at the target density, as
`aerotraj bench plan --building FILE` reports them."""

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


def test_buildings_of_the_block_plan_clear_and_covered():
    """An apartment block and a bridge of the file, planned as `aerotraj plan --margin 1` plans them
    (the goal's distance - 1 m): each within 3 s, clear and covered."""
    r = bench_file(str(OSM), margin=1.0, select=["way/396371524", "way/396370569"])
    assert [b["id"] for b in r["buildings"]] == ["way/396371524", "way/396370569"]
    for b in r["buildings"]:
        assert b["clear"] and b["min_clearance_m"] >= r["planner"]["distance"] - 1.0
        assert b["covered"] and b["below_density"] == 0 and b["min_density"] >= r["planner"]["density"]
    assert r["summary"]["all_clear"] and r["summary"]["all_covered"]
