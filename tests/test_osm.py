"""OpenStreetMap as users have it: a small residential block in Freiburg, as JOSM saves it (.osm XML)
and as overpass-turbo exports it (GeoJSON), read back from real files and planned building by building.

The block (metres east / north of node 1): house A 12 x 8 m (gabled, `height` 7, `roof:height` 3),
house B 14 x 10 m (`building:levels` 2, `roof:levels` 1, hipped, no `height`), house C 10 x 10 m
(`height` 30 feet), a 40 x 30 m courtyard block (a multipolygon whose outer and inner rings are each
split over two ways), a corner shop whose outline holds two `building:part` ways (a 4 m podium and
a tower from 4 to 10 m), a domed chapel and an L-shaped house with a hipped roof (both read in the
documented flat fallback), a street, a shop node and a relation whose member lies outside the file.
"""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
from pyproj import Geod
from typer.testing import CliRunner

from aerotraj.cli import app
from aerotraj.errors import InputError
from aerotraj.plan.flightplan import FlightPlan
from aerotraj.world import osm
from aerotraj.world.building import read_buildings

GEOD = Geod(ellps="WGS84")
FEET = 0.3048

# node id: (lat, lon), hand-placed on a 1 m grid around 47.996 N, 7.8494 E
NODES = {
    1: (47.99600000, 7.84940000), 2: (47.99600000, 7.84956109), 3: (47.99607186, 7.84956109), 4: (47.99607186, 7.84940000),
    5: (47.99600000, 7.84980272), 6: (47.99600000, 7.84999066), 7: (47.99608983, 7.84999066), 8: (47.99608983, 7.84980272),
    9: (47.99600000, 7.85020544), 10: (47.99600000, 7.85033968), 11: (47.99608983, 7.85033968), 12: (47.99608983, 7.85020544),
    13: (47.99635932, 7.84940000), 14: (47.99635932, 7.84993696), 15: (47.99662882, 7.84993696), 16: (47.99662882, 7.84940000),
    17: (47.99644916, 7.84956109), 18: (47.99644916, 7.84977587), 19: (47.99653899, 7.84977587), 20: (47.99653899, 7.84956109),
    21: (47.99635932, 7.85020544), 22: (47.99635932, 7.85033968), 23: (47.99635932, 7.85047392), 24: (47.99646712, 7.85047392),
    25: (47.99646712, 7.85033968), 26: (47.99646712, 7.85020544),
    27: (47.99600000, 7.85074240), 28: (47.99600000, 7.85084979), 29: (47.99607186, 7.85084979), 30: (47.99607186, 7.85074240),
    31: (47.99635932, 7.85074240), 32: (47.99635932, 7.85093034), 33: (47.99640424, 7.85093034), 34: (47.99640424, 7.85083637),
    35: (47.99644916, 7.85083637), 36: (47.99644916, 7.85074240),
    37: (47.99622458, 7.84926576), 38: (47.99622458, 7.85101088), 39: (47.99617966, 7.85007120),
}

# way id: (node refs, tags); the ways the buildings and the relation are made of
WAYS = {
    201: ([1, 2, 3, 4, 1], {"building": "house", "height": "7", "roof:shape": "gabled", "roof:height": "3 m",
                            "addr:street": "Lindenweg", "addr:housenumber": "1"}),
    202: ([5, 6, 7, 8, 5], {"building": "house", "building:levels": "2", "roof:levels": "1", "roof:shape": "hipped",
                            "addr:street": "Lindenweg", "addr:housenumber": "3"}),
    203: ([9, 10, 11, 12, 9], {"building": "detached", "height": "30'", "name": "Villa Dreissig"}),
    211: ([13, 14, 15], {}),  # the courtyard's outer ring, first half
    212: ([13, 16, 15], {}),  # second half, drawn the other way round
    213: ([17, 18, 19], {}),  # the courtyard itself, in two halves too
    214: ([19, 20, 17], {}),
    205: ([21, 22, 23, 24, 25, 26, 21], {"building": "retail", "height": "10", "name": "Corner shop"}),
    206: ([21, 22, 23, 24, 25, 26, 21], {"building:part": "yes", "height": "4", "name": "podium"}),
    207: ([22, 23, 24, 25, 22], {"building:part": "yes", "min_height": "4", "height": "10 m", "building:levels": "3", "name": "tower"}),
    208: ([27, 28, 29, 30, 27], {"building": "chapel", "height": "9", "roof:shape": "dome", "name": "chapel"}),
    209: ([31, 32, 33, 34, 35, 36, 31], {"building": "house", "height": "8", "roof:shape": "gambrel", "roof:height": "3", "name": "L house"}),
    220: ([37, 38], {"highway": "residential", "name": "Lindenweg"}),
}
RELATIONS = {
    301: ([("way", 211, "outer"), ("way", 212, "outer"), ("way", 213, "inner"), ("way", 214, "inner")],
          {"type": "multipolygon", "building": "apartments", "height": "12", "name": "Courtyard"}),
    302: ([("way", 9999, "outer")], {"type": "multipolygon", "building": "yes"}),  # its way lies outside the download
}
POI = (39, {"shop": "bakery", "name": "Beck"})

# name: (osm id, top (m), eave above base (m), base (m), roof shape, holes, part of)
EXPECTED = {
    "Lindenweg 1": ("way/201", 7.0, 4.0, 0.0, "gabled", 0, None),
    "Lindenweg 3": ("way/202", 9.0, 6.0, 0.0, "hipped", 0, None),
    "Villa Dreissig": ("way/203", 30 * FEET, 30 * FEET, 0.0, "flat", 0, None),
    "podium": ("way/206", 4.0, 4.0, 0.0, "flat", 0, "way/205"),
    "tower": ("way/207", 10.0, 6.0, 4.0, "flat", 0, "way/205"),
    "chapel": ("way/208", 9.0, 9.0, 0.0, "flat", 0, None),
    "L house": ("way/209", 8.0, 8.0, 0.0, "flat", 0, None),
    "Courtyard": ("relation/301", 12.0, 12.0, 0.0, "flat", 1, None),
}


def _tags_xml(tags: dict, indent: str = "    ") -> str:
    esc = lambda v: v.replace("&", "&amp;").replace('"', "&quot;").replace("<", "&lt;")  # noqa: E731
    return "".join(f'{indent}<tag k="{k}" v="{esc(v)}"/>\n' for k, v in tags.items())


def block_osm(ways=None, relations=None, nodes=None) -> str:
    """The block (or other `ways` on other `nodes`) as JOSM saves it."""
    ways = WAYS if ways is None else ways
    nodes = NODES if nodes is None else nodes
    relations = RELATIONS if relations is None else relations
    out = ["<?xml version='1.0' encoding='UTF-8'?>\n<osm version='0.6' generator='JOSM'>\n",
           "  <bounds minlat='47.9959' minlon='7.8492' maxlat='47.9967' maxlon='7.8511' origin='hand-written'/>\n"]
    for nid, (lat, lon) in nodes.items():
        tags = POI[1] if nid == POI[0] and nodes is NODES else {}
        attrs = f"id='{nid}' timestamp='2024-05-01T10:00:00Z' uid='1' user='mapper' visible='true' version='1' changeset='1' lat='{lat:.8f}' lon='{lon:.8f}'"
        out.append(f"  <node {attrs}>\n{_tags_xml(tags)}  </node>\n" if tags else f"  <node {attrs} />\n")
    for wid, (refs, tags) in ways.items():
        out.append(f"  <way id='{wid}' visible='true' version='1'>\n" + "".join(f"    <nd ref='{r}' />\n" for r in refs) + _tags_xml(tags) + "  </way>\n")
    for rid, (members, tags) in relations.items():
        out.append(f"  <relation id='{rid}' visible='true' version='1'>\n"
                   + "".join(f"    <member type='{t}' ref='{r}' role='{role}' />\n" for t, r, role in members) + _tags_xml(tags) + "  </relation>\n")
    out.append("</osm>\n")
    return "".join(out)


def _lonlat(refs) -> list[list[float]]:
    return [[NODES[r][1], NODES[r][0]] for r in refs]


def block_overpass() -> dict:
    """The block as overpass-turbo exports it: feature ids "way/201", tags flattened with "@id"
    (or nested under properties.tags, as osmtogeojson writes them), the courtyard as a MultiPolygon
    with its inner ring, a building part as a closed LineString, the shop node as a Point."""
    feats = []
    for wid in (201, 202, 203, 205, 206, 207, 208, 209):
        refs, tags = WAYS[wid]
        geom = {"type": "Polygon", "coordinates": [_lonlat(refs)]}
        if wid == 207:
            geom = {"type": "LineString", "coordinates": _lonlat(refs)}
        props = {"@id": f"way/{wid}", **tags}
        if wid in (202, 206):  # osmtogeojson's nested form
            props = {"type": "way", "id": wid, "tags": dict(tags), "relations": [], "meta": {"version": 1}}
        feats.append({"type": "Feature", "id": f"way/{wid}", "properties": props, "geometry": geom})
    outer = _lonlat([13, 14, 15, 16, 13])
    inner = _lonlat([17, 18, 19, 20, 17])
    feats.append({"type": "Feature", "id": "relation/301", "properties": {"@id": "relation/301", **RELATIONS[301][1]},
                  "geometry": {"type": "MultiPolygon", "coordinates": [[outer, inner]]}})
    feats.append({"type": "Feature", "id": "way/220", "properties": {"@id": "way/220", **WAYS[220][1]},
                  "geometry": {"type": "LineString", "coordinates": _lonlat(WAYS[220][0])}})
    feats.append({"type": "Feature", "id": "node/39", "properties": {"@id": "node/39", **POI[1]},
                  "geometry": {"type": "Point", "coordinates": _lonlat([39])[0]}})
    return {"type": "FeatureCollection", "generator": "overpass-turbo", "copyright": "OpenStreetMap contributors (ODbL)",
            "timestamp": "2024-05-01T10:00:00Z", "features": feats}


@pytest.fixture
def no_pictures(monkeypatch):
    """plan.png costs about a second a building on this machine (matplotlib), the planning a tenth of
    that: the plan tests draw nothing (tests/test_georef.py runs the real picture)."""
    monkeypatch.setattr("aerotraj.plan.figures.plot_collection", lambda run, building, path: path.write_bytes(b""))


@pytest.fixture
def block(tmp_path):
    xml = tmp_path / "block.osm"
    xml.write_text(block_osm())
    gj = tmp_path / "block.geojson"
    gj.write_text(json.dumps(block_overpass(), indent=1))
    return xml, gj


def _ring_lonlat(b, frame) -> np.ndarray:
    lat, lon, _ = frame.to_wgs84(np.column_stack([b.footprint, np.zeros(len(b.footprint))]))
    return np.column_stack([lon, lat])


def test_osm_xml_and_overpass_geojson_read_the_same_buildings(block):
    xml, gj = block
    a, b = read_buildings(xml, each_part=True), read_buildings(gj, each_part=True)
    # One frame for both: at the buildings' centroid (the street and the shop node do not move it).
    assert a.frame == b.frame
    names = [x.name for x in a.buildings]
    assert sorted(names) == sorted(EXPECTED) and [x.name for x in b.buildings] == names
    for x, y in zip(a.buildings, b.buildings):
        oid, top, eave, base, shape, holes, part_of = EXPECTED[x.name]
        for c in (x, y):
            assert (c.osm_id, c.roof_shape, len(c.holes), c.part_of) == (oid, shape, holes, part_of), c.name
            assert c.top == pytest.approx(top, abs=1e-9) and c.height == pytest.approx(eave, abs=1e-9) and c.base == base, c.name
        # Footprints within 1 cm (the same corners; a ring may start elsewhere after orientation).
        assert len(x.footprint) == len(y.footprint)
        assert max(np.linalg.norm(y.footprint - p, axis=1).min() for p in x.footprint) < 0.01
        for hx, hy in zip(x.holes, y.holes):
            assert max(np.linalg.norm(hy - p, axis=1).min() for p in hx) < 0.01
    # Against the file's own coordinates, measured on the ellipsoid (no frame of ours involved).
    fp = {x.osm_id: x for x in a.buildings}
    for oid, refs in (("way/201", [1, 2, 3, 4, 1]), ("way/209", [31, 32, 33, 34, 35, 36, 31]), ("relation/301", [13, 14, 15, 16, 13])):
        lonlat = np.array(_lonlat(refs))
        area = abs(GEOD.polygon_area_perimeter(lonlat[:, 0], lonlat[:, 1])[0])
        hole = sum(abs(GEOD.polygon_area_perimeter(*np.array(_lonlat([17, 18, 19, 20, 17])).T)[0]) for _ in fp[oid].holes)
        assert fp[oid].polygon.area == pytest.approx(area - hole, rel=1e-4)
        ring = _ring_lonlat(fp[oid], a.frame)
        for lo, la in lonlat[:-1]:
            assert GEOD.inv(np.full(len(ring), lo), np.full(len(ring), la), ring[:, 0], ring[:, 1])[2].min() < 0.01
    assert fp["way/201"].polygon.area == pytest.approx(96.0, rel=2e-3)  # 12 x 8 m, as drawn
    # What was read in a fallback, or skipped, is said; the same either way.
    for r in (a, b):
        text = "\n".join(r.warnings)
        assert "way/208: roof:shape=dome is not modelled: flat roof at the total height" in text
        assert "way/209: roof:shape=gambrel on this footprint is not modelled" in text
        assert "way/205: an outline of 2 building:parts (way/206, way/207), read in its place" in text
    assert any(w.startswith("relation/302: way/9999 not in the file") for w in a.warnings)
    assert "2 features without a building or building:part tag skipped" in b.warnings
    # Read whole (the default), the outline's parts are one building named after it, in its place.
    for whole in (read_buildings(xml), read_buildings(gj)):
        names = [x.name for x in whole.buildings]
        assert names == [{"podium": "Corner shop"}.get(x.name, x.name) for x in a.buildings if x.name != "tower"]
        shop = whole.buildings[names.index("Corner shop")]
        assert shop.osm_id == "way/205" and [p.osm_id for p in shop.parts] == ["way/206", "way/207"]
        assert (shop.base, shop.top, shop.roof_shape, shop.part_of) == (0.0, 10.0, "flat", None)
        assert shop.polygon.area == pytest.approx(fp["way/206"].polygon.area, rel=1e-9)


def test_lengths_with_units_and_levels():
    for v, m in [("22 m", 22.0), ("22m", 22.0), ("22.5", 22.5), (" 7 ", 7.0), (22, 22.0), (9.5, 9.5), ("12 metres", 12.0),
                 ("70'", 70 * FEET), ("70 ft", 70 * FEET), ("70 feet", 70 * FEET), ("5'6\"", 5 * FEET + 6 * 0.0254),
                 ("5' 6\"", 5 * FEET + 6 * 0.0254), ("0", 0.0), (".5", 0.5)]:
        assert osm.parse_length(v, "height") == pytest.approx(m), v
    for v, hint in [("tall", "metres"), ("22,5", "decimal point"), ("-3", ">= 0"), ("5 km", "metres"), (True, "metres"),
                    ("2;3", "metres"), ("nan", "metres"), (float("inf"), "finite"), (None, "metres")]:
        with pytest.raises(InputError) as e:
            osm.parse_length(v, "way/1 height")
        assert e.value.field == "way/1 height" and e.value.value == v and hint in e.value.limit, v
    assert osm.parse_count("3", "l") == 3.0 and osm.parse_count(2, "l") == 2.0
    for v in ("two", "-1", "2;3", ""):
        with pytest.raises(InputError):
            osm.parse_count(v, "building:levels")

    fp = np.array([[0.0, 0.0], [12.0, 0.0], [12.0, 8.0], [0.0, 8.0]])
    shape = lambda **tags: osm.building_shape(tags, fp, lambda k: f"way/1 {k}")  # noqa: E731
    L = osm.LEVEL_HEIGHT
    assert L == 3.0
    s = shape(**{"building:levels": "4"})
    assert (s.base, s.height, s.roof_height, s.roof_shape) == (0.0, 4 * L, 0.0, "flat") and s.source == "4 levels x 3 m"
    s = shape(**{"building:levels": "2", "roof:levels": "1", "roof:shape": "gabled"})
    assert (s.height, s.roof_height, s.top) == (2 * L, L, 3 * L)
    s = shape(**{"height": "30'", "building:levels": "12"})  # height wins over levels
    assert s.top == pytest.approx(30 * FEET) and s.source == "height=30'"
    s = shape(**{"building:levels": "5", "building:min_level": "2"})  # a part on levels 2..5
    assert (s.base, s.top) == (2 * L, 5 * L)
    s = shape(**{"height": "10", "min_height": "2 m", "roof:shape": "hipped", "roof:height": "3"})
    assert (s.base, s.height, s.roof_height) == (2.0, 5.0, 3.0)
    s = shape(**{"height": "10", "roof:shape": "gabled", "roof:angle": "45"})  # half the 8 m side at 45 degrees
    assert s.roof_height == pytest.approx(4.0)
    s = shape(**{"height": "10", "roof:shape": "gabled"})  # the default pitch: a quarter of the short side
    assert s.roof_height == pytest.approx(2.0) and s.height == pytest.approx(8.0)
    s = shape(**{"height": "10", "roof:shape": "gabled", "roof:orientation": "across", "roof:direction": "NE"})
    assert s.across and s.roof_direction == 45.0


@pytest.mark.parametrize("value", osm.OSM_ROOF_SHAPES + ("pyramid", "Gabled"))
def test_every_osm_roof_shape_reads_modelled_or_in_the_documented_fallback(value):
    lon, lat, d = 7.8494, 47.996, 1.2e-4
    ring = [[lon, lat], [lon + d, lat], [lon + d, lat + d * 0.7], [lon, lat + d * 0.7], [lon, lat]]
    f = {"type": "Feature", "id": "way/7", "properties": {"building": "yes", "height": "11", "roof:shape": value, "roof:height": "3"},
         "geometry": {"type": "Polygon", "coordinates": [ring]}}
    got = read_buildings(f)
    (b,) = got.buildings
    assert b.top == pytest.approx(11.0)
    if value in osm.MODELLED_SHAPES:
        assert b.roof_shape == value and got.warnings == []
        assert b.roof_height == (0.0 if value == "flat" else 3.0)
    elif value in osm.UNDER_GABLED:
        assert b.roof_shape == "gabled" and got.warnings == [f"way/7: roof:shape={value} is not modelled: read as gabled, whose surface lies above it"]
    else:
        assert b.roof_shape == "flat" and b.height == pytest.approx(11.0)
        known = "is not modelled" if value in osm.OSM_ROOF_SHAPES else "is not an OSM roof:shape"
        assert got.warnings == [f"way/7: roof:shape={value} {known}: flat roof at the total height (a box around the real roof)"]


def test_roof_heights_nobody_tagged_and_other_inputs(tmp_path):
    fp = np.array([[0.0, 0.0], [12.0, 0.0], [12.0, 8.0], [0.0, 8.0]])
    shape = lambda **tags: osm.building_shape(tags, fp, lambda k: f"way/1 {k}")  # noqa: E731
    # An unmodelled roof with no height of its own still counts towards a top from levels.
    s = shape(**{"building:levels": "2", "roof:shape": "dome"})
    assert s.fallback and s.roof_shape == "flat" and s.top == pytest.approx(6.0 + 2.0)
    # The default pitch (a quarter of the 8 m side) does not fit under a 2 m top: half the height.
    s = shape(**{"height": "2", "roof:shape": "hipped"})
    assert s.roof_height == pytest.approx(1.0) and s.height == pytest.approx(1.0)
    with pytest.raises(InputError) as e:  # a roof:height that does not fit is the mapper's, and said so
        shape(**{"height": "2", "roof:shape": "hipped", "roof:height": "2"})
    assert e.value.field == "way/1 height"
    # Overpass API JSON is not GeoJSON: said so.
    with pytest.raises(InputError) as e:
        read_buildings({"version": 0.6, "elements": [{"type": "way", "id": 1}]})
    assert "Overpass JSON" in e.value.limit
    # JOSM numbers objects it has not uploaded below zero; messages still name them.
    path = tmp_path / "new.osm"
    path.write_text(block_osm({-5: ([1, 2, 3, 4, 1], {"building": "yes", "height": "much"})}, {}))
    with pytest.raises(InputError) as e:
        read_buildings(path)
    assert e.value.field == "way/-5 height" and e.value.value == "much"


BAD_TAGS = {  # way: tag edits -> (field, value, words of the limit)
    "negative height": (203, {"height": "-9 m"}, "way/203 height", "-9 m", ">= 0 m"),
    "height not a number": (203, {"height": "tall"}, "way/203 height", "tall", "feet"),
    "min_height at the top": (203, {"min_height": "30'"}, "way/203 min_height", "30'", "below the building's top"),
    "min_height above the top": (201, {"min_height": "8"}, "way/201 min_height", "8", "below the building's top"),
    "negative levels": (202, {"building:levels": "-2"}, "way/202 building:levels", "-2", ">= 0 levels"),
    "roof taller than the building": (201, {"roof:height": "9"}, "way/201 height", "7", "must exceed min_height + roof:height"),
    "roof height not a number": (201, {"roof:height": "steep"}, "way/201 roof:height", "steep", "metres"),
    "no height at all": (203, {"height": None}, "way/203 height", None, "height or building:levels is required"),
    "bad direction": (201, {"roof:direction": "up"}, "way/201 roof:direction", "up", "cardinal"),
}


def _edited(way: int, edits: dict) -> dict:
    ways = copy.deepcopy(WAYS)
    for k, v in edits.items():
        if v is None:
            ways[way][1].pop(k, None)
        else:
            ways[way][1][k] = v
    return ways


@pytest.mark.parametrize("case", list(BAD_TAGS))
def test_bad_tags_name_the_way_the_tag_and_the_value(case, tmp_path):
    way, edits, field, value, limit = BAD_TAGS[case]
    path = tmp_path / "block.osm"
    path.write_text(block_osm(_edited(way, edits)))
    with pytest.raises(InputError) as e:
        read_buildings(path)
    assert (e.value.field, e.value.value) == (field, value) and limit in e.value.limit
    r = CliRunner().invoke(app, ["plan", "--building", str(path), "--out", str(tmp_path / "run")])
    assert r.exit_code == 2 and "Traceback" not in r.output
    assert r.output.strip().splitlines() == [f"error: {field} = {value!r}: {e.value.limit}"]
    # The same tag in the overpass-turbo export names the same way.
    fc = block_overpass()
    for f in fc["features"]:
        if f["id"] == f"way/{way}":
            tags = f["properties"]["tags"] if "tags" in f["properties"] else f["properties"]
            tags.update({k: v for k, v in edits.items() if v is not None})
            for k in [k for k, v in edits.items() if v is None]:
                tags.pop(k)
    with pytest.raises(InputError) as e2:
        read_buildings(fc)
    assert (e2.value.field, e2.value.value) == (field, value)


def test_osm_xml_structure_errors_and_skips(tmp_path):
    def read(ways=None, relations=None, text=None):
        p = tmp_path / "x.osm"
        p.write_text(text if text is not None else block_osm(ways, relations))
        return read_buildings(p)

    # Outer ways that do not join end to end: named with the node where the ring stays open.
    rel = copy.deepcopy(RELATIONS)
    ways = copy.deepcopy(WAYS)
    ways[212] = ([13, 16], {})
    with pytest.raises(InputError) as e:
        read(ways, rel)
    assert e.value.field == "relation/301" and "open at node/" in e.value.value and "join end to end" in e.value.limit
    # An inner ring outside every outer ring.
    ways = copy.deepcopy(WAYS)
    ways[213], ways[214] = ([27, 28, 29], {}), ([29, 30, 27], {})
    with pytest.raises(InputError) as e:
        read(ways)
    assert e.value.field == "relation/301" and e.value.limit == "lies in no outer ring"
    # A building way that is not closed.
    ways = copy.deepcopy(WAYS)
    ways[203] = ([9, 10, 11, 12], WAYS[203][1])
    with pytest.raises(InputError) as e:
        read(ways)
    assert e.value.field == "way/203" and "must be closed" in e.value.limit
    # A way whose nodes the download does not hold is skipped, said so; a deleted one (JOSM) is not read.
    ways = copy.deepcopy(WAYS)
    ways[230] = ([1, 2, 777, 1], {"building": "shed", "height": "3"})
    text = block_osm(ways).replace("<way id='208' visible='true'", "<way id='208' action='delete' visible='true'")
    got = read(text=text)
    assert "way/230: node/777 not in the file; skipped" in got.warnings
    assert "chapel" not in [b.name for b in got.buildings] and len(got.buildings) == 6  # the shop's two parts one building
    # Not OSM XML at all.
    for text, words in (("<gpx></gpx>", "root element is <gpx>"), ("<osm><node id='1'", "not valid OSM XML"),
                        ("<osm version='0.6'></osm>", "holds no building")):
        with pytest.raises(InputError) as e:
            read(text=text)
        assert words in e.value.limit


def test_geojson_forms_overpass_turbo_writes(tmp_path):
    fc = block_overpass()
    # A multipolygon of two separate outer rings: one building per polygon, one id for both.
    two = [[_lonlat([1, 2, 3, 4, 1])], [_lonlat([9, 10, 11, 12, 9])]]
    fc["features"].append({"type": "Feature", "id": "relation/303", "properties": {"@id": "relation/303", "building": "yes", "height": "6",
                                                                                    "name": "twins", "@relations": [{"role": "outer"}]},
                           "geometry": {"type": "MultiPolygon", "coordinates": two}})
    # A building mapped as a point has no footprint.
    fc["features"].append({"type": "Feature", "id": "node/40", "properties": {"@id": "node/40", "building": "hut"},
                           "geometry": {"type": "Point", "coordinates": [7.8495, 47.9961]}})
    got = read_buildings(fc, select=["relation/303"])
    assert [b.name for b in got.buildings] == ["twins #1", "twins #2"] and {b.osm_id for b in got.buildings} == {"relation/303"}
    assert [round(b.polygon.area) for b in got.buildings] == [96, 100]
    assert "node/40: a building mapped as a point has no footprint; skipped" in got.warnings
    # An unclosed LineString building is refused by name.
    (tower,) = [f for f in fc["features"] if f["id"] == "way/207"]
    tower["geometry"]["coordinates"].pop()
    with pytest.raises(InputError) as e:
        read_buildings(fc)
    assert e.value.field == "way/207 geometry.coordinates" and "must be a closed way" in e.value.limit


def test_many_buildings_at_once(tmp_path):
    # A district of 20 x 15 houses (10 x 8 m, 14 m apart) as one .osm file: read in seconds.
    nodes, ways = {}, {}
    lat0, lon0, k = -33.9249, 18.4241, 0  # Cape Town, in the southern hemisphere
    for i in range(20):
        for j in range(15):
            refs = []
            for dx, dy in ((0, 0), (10, 0), (10, 8), (0, 8)):
                k += 1
                x, y = 24 * i + dx, 22 * j + dy
                nodes[k] = (lat0 + y / 110_900.0, lon0 + x / (111_320.0 * math.cos(math.radians(lat0))))
                refs.append(k)
            ways[10_000 + 100 * i + j] = (refs + refs[:1], {"building": "house", "building:levels": str(1 + (i + j) % 3)})
    path = tmp_path / "district.osm"
    path.write_text(block_osm(ways, {}, nodes))
    import time

    t0 = time.perf_counter()
    got = read_buildings(path)
    assert time.perf_counter() - t0 < 5.0
    assert len(got.buildings) == 300 and got.warnings == []
    assert {b.top for b in got.buildings} == {3.0, 6.0, 9.0}
    assert all(b.polygon.area == pytest.approx(80.0, rel=5e-3) for b in got.buildings)


def _sides_waypoints(folder):
    """The sides tour's waypoints of a run folder as exported to QGroundControl: lon, lat, metres above home."""
    plan = FlightPlan.load(folder / "plan.json")
    qgc = json.loads((folder / "plan.plan").read_text())["mission"]
    wps = np.array([it["params"][4:7] for it in qgc["items"] if it["command"] == 16])  # lat, lon, rel
    assert len(wps) == len(plan.waypoints)
    sides = next(t for t in plan.tours if t.surface == "sides")
    return wps[sides.first : sides.last + 1][:, [1, 0, 2]], wps, plan


RINGS = {f"way/{w}": [WAYS[w][0]] for w in (201, 202, 203, 206, 207, 208, 209)} | {"relation/301": [[13, 14, 15, 16, 13], [17, 18, 19, 20, 17]]}
WHOLE = {k: v for k, v in RINGS.items() if k not in ("way/206", "way/207")} | {"way/205": [WAYS[205][0]]}  # the shop's parts as one


def test_plan_every_building_of_the_block(block, tmp_path, no_pictures):
    from test_georef import _distance_to_edges, _edge_samples

    xml, _ = block
    out = tmp_path / "run"
    r = CliRunner().invoke(app, ["plan", "--building", str(xml), "--out", str(out)])
    assert r.exit_code == 0, r.output
    summary = json.loads((out / "summary.json").read_text())
    rows = {row["id"]: row for row in summary["buildings"]}
    assert set(rows) == set(WHOLE)
    assert f"7 buildings -> {out} (summary.json)" in r.output and "Corner shop (2 parts)" in r.output
    # The corner shop is one flight around both parts: the stand-off from each (and from the neighbours), every exposed face
    # covered but where the neighbours leave no room for the stand-off (out of reach, said).
    assert [(p["id"], p["below_density"] - p["out_of_reach"]) for p in rows["way/205"]["parts"]] == [("way/206", 0), ("way/207", 0)]
    assert min(p["min_clearance_m"] for p in rows["way/205"]["parts"]) >= summary["planner"]["distance"] - summary["planner"]["margin"]
    distance, margin = summary["planner"]["distance"], summary["planner"]["margin"]
    for oid, row in rows.items():
        folder = out / row["folder"]
        assert row["folder"] == oid.replace("/", "-") and all((folder / f).is_file() for f in ("plan.json", "plan.plan", "plan.kml", "plan.png", "config.json"))
        cfg = json.loads((folder / "config.json").read_text())
        assert cfg["id"] == oid and cfg["frame"] == summary["frame"]
        assert row["planning_s"] < 3.0, (oid, row["planning_s"])  # the goal: <= 3 s per building
        assert row["min_clearance_m"] >= distance - margin  # from the building and its neighbours (each planned among them)
        assert row["nearest_other"] not in (None, oid)  # every flight here comes near a neighbour, never "near" itself
        assert row["clearance_from_others_m"] >= distance - margin, (oid, row["clearance_from_others_m"])
        # The exported sides tour, in WGS84, against the walls exactly as the file draws them.
        tour, wps, _ = _sides_waypoints(folder)
        rings = [_edge_samples(_lonlat(refs), step=0.2) for refs in WHOLE[oid]]
        low = tour[:, 2] < row["top_m"]  # beside the walls, not above the roof (pushed up out of a street, or flying over)
        outer = _distance_to_edges(tour[:, 0], tour[:, 1], rings[0])[low]
        assert abs(outer.min() - distance) <= 1.0, (oid, outer.min())
        every = np.minimum.reduce([_distance_to_edges(tour[:, 0], tour[:, 1], s) for s in rings])
        assert np.all(every[low] >= distance - 1.0), (oid, every[low].round(2))
        assert wps[:, 2].min() >= -0.5, (oid, wps[:, 2].min())  # never below the ground it takes off from
    # The chapel's 8 x 8 m roof is one cell: a tour of two nodes (take-off and the cell), there and back.
    assert json.loads((out / "way-208" / "plan.json").read_text())["meta"]["tours"]["roof"]["cells"] == 1
    # The courtyard is narrower than twice the stand-off: its walls inside are reported, not flown into.
    court = json.loads((out / "relation-301" / "plan.json").read_text())["meta"]["tours"]["sides"]
    assert court["unreachable_cells"]
    # Each flight planned among the neighbours: none passes through one (planned one building at a time, way/202's did).
    assert not any("its flight passes" in w for w in summary["warnings"])
    assert "warning: way/208: roof:shape=dome is not modelled" in r.output


def test_plan_id_selects_buildings(block, tmp_path, no_pictures):
    xml, gj = block
    run = CliRunner()
    for path, sel in ((xml, "way/203"), (gj, "203"), (xml, "Villa Dreissig")):
        out = tmp_path / f"one-{sel.replace('/', '-').replace(' ', '-')}-{path.suffix[1:]}"
        r = run.invoke(app, ["plan", "--building", str(path), "--id", sel, "--out", str(out)])
        assert r.exit_code == 0, r.output
        assert r.output.startswith("Villa Dreissig: ") and not (out / "summary.json").exists()  # one building: the run folder is its plan
        plan = FlightPlan.load(out / "plan.json")
        assert plan.meta["building"] == "Villa Dreissig"
    # The outline of parts is one building of its parts; with --each-part it stands for its parts, a flight each.
    out = tmp_path / "shop"
    r = run.invoke(app, ["plan", "--building", str(xml), "--id", "way/205", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert r.output.startswith("Corner shop: ") and "  part tower (way/207): 4-10 m, flat, 5 faces, clearance " in r.output
    assert [p["name"] for p in FlightPlan.load(out / "plan.json").meta["parts"]] == ["podium", "tower"]
    r = run.invoke(app, ["plan", "--building", str(xml), "--id", "way/205", "--each-part", "--out", str(tmp_path / "parts")])
    assert r.exit_code == 0, r.output
    rows = json.loads((tmp_path / "parts" / "summary.json").read_text())["buildings"]
    assert [row["id"] for row in rows] == ["way/206", "way/207"] and "tower (part of way/205)" in r.output
    r = run.invoke(app, ["plan", "--building", str(gj), "--id", "Lindenweg 1", "--id", "relation/301", "--out", str(tmp_path / "two")])
    assert r.exit_code == 0, r.output
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == ["relation-301", "summary.json", "way-201"]
    # An id the file does not have.
    r = run.invoke(app, ["plan", "--building", str(xml), "--id", "way/999", "--out", str(tmp_path / "none")])
    assert r.exit_code == 2 and r.output.startswith("error: id = 'way/999': matches no building in the file; it has way/201 (Lindenweg 1)")
    # --id reads only what it selects: another building's bad tag does not stop it.
    bad = tmp_path / "bad.osm"
    bad.write_text(block_osm(_edited(208, {"height": "-9"})))
    r = run.invoke(app, ["plan", "--building", str(bad), "--id", "way/201", "--id", "way/203", "--out", str(tmp_path / "sel")])
    assert r.exit_code == 0, r.output
    assert "clearance from the buildings not planned is not checked (way/208 height = '-9'" in r.output
    r = run.invoke(app, ["plan", "--building", "small-rect", "--id", "way/1", "--out", str(tmp_path / "preset")])
    assert r.exit_code == 2 and "error: id = ['way/1']: selects buildings of a GeoJSON or .osm file" in r.output


def test_demo_scene_takes_an_osm_file(block, tmp_path):
    import shapely

    from aerotraj.commands.demo import _load_scene
    from aerotraj.world.parts import PartedBuilding

    xml, _ = block
    scene = _load_scene(str(xml), 0)
    got = read_buildings(xml)
    assert scene.frame == got.frame and scene.name == "block" and len(scene.buildings) == 7
    assert {b.osm_id for b in scene.buildings} == set(WHOLE)
    # The tower stands on the podium (min_height 4 m): one building of two parts, on the podium's ground.
    (shop,) = [b for b in scene.buildings if isinstance(b, PartedBuilding)]
    assert [p.base for p in shop.parts] == [0.0, 4.0] and shop.base == 0.0
    assert abs(float(scene.ground_height(*shop.polygon.representative_point().coords[0])) - shop.base) < 1e-9
    # The take-off pad is clear of every building.
    walls = shapely.union_all([b.polygon for b in scene.buildings])
    assert walls.distance(shapely.Point(scene.origin[:2])) >= 20.0


def test_simulate_flies_a_plan_of_one_house_in_the_osm_scene(tmp_path, no_pictures):
    from aerotraj.sim.recording import read_metadata

    path = tmp_path / "houses.osm"
    path.write_text(block_osm({k: v for k, v in WAYS.items() if k != 207}))
    run = CliRunner()
    r = run.invoke(app, ["plan", "--building", str(path), "--id", "Villa Dreissig", "--out", str(tmp_path / "plan")])
    assert r.exit_code == 0, r.output
    r = run.invoke(app, ["simulate", "--plan", str(tmp_path / "plan" / "plan.json"), "--scene", str(path), "--out", str(tmp_path / "sim"),
                         "--duration", "0.5", "--lidar", "ouster-os1-32@512x10"])
    assert r.exit_code == 0, r.output
    frame = json.loads((tmp_path / "plan" / "config.json").read_text())["frame"]
    origin = read_metadata(tmp_path / "sim" / "flight.mcap")["origin"]
    assert [origin["lat"], origin["lon"], origin["alt"]] == list(frame.values())
