"""OpenStreetMap buildings as users have them: tags -> heights and roof, files -> GeoJSON features.

**Tags** (`building_shape`), following Simple 3D Buildings (wiki.openstreetmap.org/wiki/Simple_3D_Buildings):

* `height` is the total height, ground to the top of the roof; `min_height` lifts the bottom of the
  walls; `roof:height` is the roof's own height. Lengths are metres ("22", "22.5", "22 m", "22m") or
  feet ("70'", "70 ft", "5'6\\""), feet converted at 0.3048 m.
* Without `height`: `building:levels` (levels above the ground, roof levels excluded) times
  `LEVEL_HEIGHT` plus the roof's height; without `min_height`: `building:min_level` times
  `LEVEL_HEIGHT`; without `roof:height`: `roof:levels` times `LEVEL_HEIGHT`, else `roof:angle`
  (degrees) over half the footprint's short side (the whole side for a skillion), else a quarter of
  the short side (about a 27-degree gable; at most half the height under a given `height`). An
  unmodelled roof's height counts the same way towards a top from levels. `LEVEL_HEIGHT` is 3 m, the default the OSM wiki gives
  (Key:roof:levels, "Default height of a level is 3 meters"); renderers differ (OSM2World 2.5 m,
  osm2pgsql's 3D buildings example 4 m), so a measured `height` always wins.
* `roof:shape`: flat, gabled, hipped, pyramidal, skillion, gambrel and mansard are modelled
  (`aerotraj.world.roofs`; on L, T, U footprints and courtyards `aerotraj.world.skeleton`).
  half-hipped, side_hipped and side_half-hipped are read as gabled, whose surface lies above
  theirs everywhere (they cut the gable's top corners). Every other value (dome, onion, round,
  cone, saltbox, gabled_height_moved, crosspitched, sawtooth, butterfly, zakomar, many, or one OSM
  does not know), and a modelled pitched roof on a footprint the roof model does not take (gambrel
  off convex ones, pyramidal where no apex sees every side, gabled without a wing end), becomes a
  flat roof at the total height: a box around the real roof, so a flight planned around it keeps
  its stand-off from the real one (the roof is then scanned from farther than planned). Each such
  fallback is a warning in the result.
* `min_height` may be negative: aerotraj's own GeoJSON (`Building.to_geojson_feature`, recon's
  buildings.geojson) writes the ground's elevation in the mission frame there, and `height` as the
  top in that frame.
* No `height` and no `building:levels`: an `InputError` naming the way and the way out, or given a
  `default_height` (`read_buildings(default_height=)`, `plan --default-height`) that height, warned of.
* A wrong value (not a number, negative, `min_height` at or above the top, a roof taller than the
  building) is an `InputError` naming the way (or feature), the tag and the value. A tag that a
  stronger one makes unnecessary (`building:levels` beside `height`) is not read. Selecting buildings
  (`read_buildings(..., select=)`, `plan --id`) reads only their tags: one bad tag elsewhere does not stop them.

**Files** (`read_source`): GeoJSON FeatureCollections as overpass-turbo exports them (feature `id`
"way/123" or `properties["@id"]`, tags in `properties` or nested under `properties.tags` as
osmtogeojson writes them, Polygon / MultiPolygon with inner rings, closed ways as closed
LineStrings), and `.osm` XML as JOSM saves it and the OSM API's `map` call returns it: nodes with
lat/lon, ways with `nd` refs, `type=multipolygon` relations whose outer and inner rings may each be
split over several ways, joined here by their shared end nodes. Only features tagged `building` or
`building:part` are read (a file with no such tag at all is read whole, as a file of footprints).
An object that refers to something the file does not hold (a relation whose member ways lie
outside the download) is skipped with a warning; a building way that is not closed, or rings that
do not join, is an `InputError` naming it.

**Parts**: a `building:part` is read as a `Building` of its own, with its `min_height` / `height`.
An outline (`building`) that contains parts is not a volume of its own in Simple 3D Buildings (its
parts are), so its parts are read in its place, and selecting the outline selects its parts;
`read_buildings` makes them one `aerotraj.world.parts.PartedBuilding` named after the outline
(side by side or stacked, planned as one flight; `each_part=True`, `aerotraj plan --each-part`: each
part a building and a flight of its own). A part that no outline holds is a building of its own.

The XML is read by `aerotraj.world.osmxml`.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from aerotraj.errors import InputError, require
from aerotraj.world.roofs import PITCHED_SHAPES

LEVEL_HEIGHT = 3.0  # m per level (OSM wiki, Key:roof:levels)
FOOT, INCH = 0.3048, 0.0254  # m
MODELLED_SHAPES = ("flat", *PITCHED_SHAPES)
# OSM roof:shape values whose surface lies below the gabled roof's everywhere.
UNDER_GABLED = ("half-hipped", "side_hipped", "side_half-hipped")
OSM_ROOF_SHAPES = (*MODELLED_SHAPES, *UNDER_GABLED, "dome", "onion", "round", "cone", "saltbox", "gabled_height_moved",
                   "crosspitched", "sawtooth", "butterfly", "zakomar", "many", "double_saltbox", "quadruple_saltbox")
_DEFAULT_PITCH = 0.25  # roof height / short side when no tag gives it (about 27 degrees on a gable)

_NUM = r"[+-]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][+-]?\d+)?"
_METRES = re.compile(rf"^({_NUM})\s*(?:m|metres?|meters?)?$", re.IGNORECASE)
_FEET = re.compile(rf"^({_NUM})\s*(?:'|′|ft|feet|foot)\s*(?:({_NUM})\s*(?:\"|″|''|in|inch|inches))?$", re.IGNORECASE)
_INCHES = re.compile(rf"^({_NUM})\s*(?:\"|″|in|inch|inches)$", re.IGNORECASE)
_LENGTH_FORMS = "a length in metres ('22', '22.5 m') or feet ('70'', '70 ft', '5'6\"')"


def parse_length(value, field_name: str, negative: bool = False) -> float:
    """An OSM length tag in metres (>= 0 unless `negative`): a number, metres with or without 'm',
    or feet/inches."""
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise InputError(field_name, value, f"must be {_LENGTH_FORMS}")
    if isinstance(value, str):
        s = value.strip()
        if m := _METRES.match(s):
            v = float(m.group(1))
        elif m := _FEET.match(s):
            v = float(m.group(1)) * FOOT + float(m.group(2) or 0.0) * INCH
        elif m := _INCHES.match(s):
            v = float(m.group(1)) * INCH
        else:
            hint = " (with a decimal point, not a comma)" if re.fullmatch(r"\s*\d+,\d+\s*(m)?\s*", s) else ""
            raise InputError(field_name, value, f"must be {_LENGTH_FORMS}{hint}")
    else:
        v = float(value)
    require(math.isfinite(v), field_name, value, "must be a finite length")
    require(negative or v >= 0, field_name, value, "must be >= 0 m")
    return v


def parse_count(value, field_name: str) -> float:
    """An OSM level count (building:levels, roof:levels, building:min_level): a number >= 0."""
    number = isinstance(value, (int, float)) and not isinstance(value, bool)
    v = float(value) if number or (isinstance(value, str) and re.fullmatch(rf"\s*{_NUM}\s*", value)) else None
    require(v is not None and math.isfinite(v), field_name, value, "must be a number of levels (e.g. '2')")
    require(v >= 0, field_name, value, "must be >= 0 levels")
    return v


_CARDINAL = {n: 22.5 * k for k, n in enumerate("N NNE NE ENE E ESE SE SSE S SSW SW WSW W WNW NW NNW".split())}


def parse_compass(value, field_name: str) -> float:
    """roof:direction: degrees clockwise from north, or a cardinal direction (N, NNE, ...)."""
    if isinstance(value, str) and value.strip().upper() in _CARDINAL:
        return _CARDINAL[value.strip().upper()]
    try:
        d = float(value)
    except (TypeError, ValueError):
        raise InputError(field_name, value, "must be degrees clockwise from north or a cardinal direction (N, NE, ...)") from None
    require(math.isfinite(d), field_name, value, "must be finite degrees")
    return d


@dataclass(frozen=True)
class BuildingShape:
    """What a building's tags say about its volume (metres)."""

    base: float  # bottom of the walls above the ground
    height: float  # top of the walls above `base`
    roof_shape: str  # one that Building models
    roof_height: float  # above the top of the walls
    roof_direction: float | None  # roof:direction, degrees clockwise from north
    across: bool  # roof:orientation=across
    fallback: bool  # the roof is the flat box around an unmodelled one
    source: str  # where the height came from, e.g. "height=30'" or "2 levels x 3 m + roof 3 m"
    warnings: tuple[str, ...] = ()

    @property
    def top(self) -> float:
        return self.base + self.height + self.roof_height


def _short_side(footprint: np.ndarray) -> float:
    import shapely

    rect = np.asarray(shapely.minimum_rotated_rectangle(shapely.Polygon(footprint)).exterior.coords)[:4]
    return float(min(np.linalg.norm(rect[1] - rect[0]), np.linalg.norm(rect[2] - rect[1])))


def _roof_height(get, shape: str, footprint: np.ndarray, field_of) -> tuple[float, str]:
    """(metres, where from) of a roof that is not flat: roof:height, roof:levels, roof:angle, else
    the default pitch."""
    if get("roof:height") is not None:
        h = parse_length(get("roof:height"), field_of("roof:height"))
        return h, f"roof {h:g} m"
    if get("roof:levels") is not None and parse_count(get("roof:levels"), field_of("roof:levels")) > 0:
        n = parse_count(get("roof:levels"), field_of("roof:levels"))
        return n * LEVEL_HEIGHT, f"roof {n:g} levels x {LEVEL_HEIGHT:g} m"
    w = _short_side(footprint)
    if get("roof:angle") is not None:
        a = parse_compass(get("roof:angle"), field_of("roof:angle"))
        require(0 < a < 90, field_of("roof:angle"), get("roof:angle"), "must be degrees in (0, 90)")
        return math.tan(math.radians(a)) * (w if shape == "skillion" else w / 2), f"roof at {a:g} degrees"
    return _DEFAULT_PITCH * w, "roof at the default pitch"


def _top(get, field_of, roof_h: float, roof_src: str, default_height: float | None, warnings: list) -> tuple[float, str, object, str]:
    """(total height, its field, value and source): `height`, `building:levels`, else `default_height` (warned of)."""
    if get("height") is not None:
        return parse_length(get("height"), field_of("height")), field_of("height"), get("height"), f"height={get('height')}"
    if get("building:levels") is not None:
        levels = parse_count(get("building:levels"), field_of("building:levels"))
        source = f"{levels:g} levels x {LEVEL_HEIGHT:g} m" + (f" + {roof_src}" if roof_src else "")
        return levels * LEVEL_HEIGHT + roof_h, field_of("building:levels"), get("building:levels"), source
    require(default_height is not None, field_of("height"), None, "is missing: height or building:levels is required to plan around "
            "a building (or --default-height H, read_buildings(default_height=H))")
    warnings.append(f"neither height nor building:levels: read at the default height {default_height:g} m (--default-height)")
    return float(default_height), "default_height", default_height, f"the default height {default_height:g} m"


def building_shape(tags: dict, footprint: np.ndarray, field_of, default_height: float | None = None) -> BuildingShape:
    """Heights and roof from OSM tags (see the module docstring); `footprint` (M,2) ENU metres;
    `field_of(tag)` names a tag in error messages; `default_height`: the top when no tag gives one."""
    get = lambda k: tags.get(k) if tags.get(k) not in (None, "") else None  # noqa: E731
    warnings = []
    raw = get("roof:shape")
    shape = "flat" if raw is None else str(raw).strip()
    fallback = False
    if shape in UNDER_GABLED:
        warnings.append(f"roof:shape={shape} is not modelled: read as gabled, whose surface lies above it")
        shape = "gabled"
    elif shape not in MODELLED_SHAPES:
        known = "is not modelled" if shape in OSM_ROOF_SHAPES else "is not an OSM roof:shape"
        warnings.append(f"roof:shape={shape} {known}: flat roof at the total height (a box around the real roof)")
        fallback = True

    if get("min_height") is not None:
        base = parse_length(get("min_height"), field_of("min_height"), negative=True)
        base_tag = "min_height"
    elif get("building:min_level") is not None:
        base = parse_count(get("building:min_level"), field_of("building:min_level")) * LEVEL_HEIGHT
        base_tag = "building:min_level"
    else:
        base, base_tag = 0.0, None

    roof_h, roof_src = (0.0, "") if shape == "flat" else _roof_height(get, shape, footprint, field_of)
    total, top_field, top_value, source = _top(get, field_of, roof_h, roof_src, default_height, warnings)
    if base_tag is not None:
        require(base < total, field_of(base_tag), get(base_tag), f"must be below the building's top ({total:g} m from {source})")
    require(math.isfinite(total) and total > 0, top_field, top_value, "must give a height > 0 m")
    if roof_src == "roof at the default pitch" and base + roof_h >= total:  # a guess that does not fit under the top
        roof_h, roof_src = 0.5 * (total - base), "roof of half the height (the default pitch is too high for it)"
    if fallback:
        return BuildingShape(base, total - base, "flat", 0.0, None, False, True, source, tuple(warnings))
    if shape != "flat":
        require(base + roof_h < total, top_field, top_value, f"total height must exceed min_height + roof:height = {base + roof_h:g} m (and be > 0)")
    direction = None
    if get("roof:direction") is not None and shape != "flat":
        direction = parse_compass(get("roof:direction"), field_of("roof:direction"))
    orient = get("roof:orientation") or "along"
    require(orient in ("along", "across"), field_of("roof:orientation"), orient, "must be 'along' or 'across'")
    return BuildingShape(base, total - base - roof_h, shape, roof_h, direction, orient == "across" and shape != "flat", False, source,
                         tuple(warnings))


# --- features ----------------------------------------------------------------------------------
_OSM_ID = re.compile(r"^(node|way|relation)/(-?\d+)$")  # JOSM numbers new objects below 0
_META = ("id", "type", "tags", "meta", "relations", "timestamp", "version", "changeset", "user", "uid")


def feature_id(feature: dict) -> str:
    """The OSM id of a GeoJSON feature ("way/123"), from its `id`, `properties["@id"]` or
    osmtogeojson's `properties.type` / `properties.id`; else its GeoJSON id as text, or ""."""
    props = feature.get("properties") if isinstance(feature.get("properties"), dict) else {}
    for cand in (feature.get("id"), props.get("@id")):
        if isinstance(cand, str) and _OSM_ID.match(cand.strip()):
            return cand.strip()
    if props.get("type") in ("node", "way", "relation") and str(props.get("id", "")).isdigit():
        return f"{props['type']}/{props['id']}"
    fid = feature.get("id")
    return "" if fid is None or isinstance(fid, (dict, list)) else str(fid)


def feature_tags(feature: dict) -> dict:
    """The OSM tags of a GeoJSON feature: `properties.tags` (osmtogeojson) or the properties
    themselves, without overpass-turbo's "@" metadata (@id, @relations, @timestamp...)."""
    props = feature.get("properties")
    if not isinstance(props, dict):
        return {}
    if isinstance(props.get("tags"), dict):
        return dict(props["tags"]) | {k: v for k, v in props.items() if k not in _META and not k.startswith("@")}
    return {k: v for k, v in props.items() if not k.startswith("@")}


def is_building(tags: dict) -> bool:
    return any(tags.get(k) not in (None, "", "no") for k in ("building", "building:part"))


def is_part(tags: dict) -> bool:
    return tags.get("building:part") not in (None, "", "no")


def display_name(tags: dict, osm_id: str, index: int) -> str:
    """A building's name: its `name`, else its address, else its OSM id, else building-<index>."""
    if tags.get("name"):
        return str(tags["name"])
    street, number = tags.get("addr:street"), tags.get("addr:housenumber")
    if street and number:
        return f"{street} {number}"
    return osm_id or f"building-{index}"


@dataclass
class OsmFeature:
    """One building feature of a file: where it is, what it is called, what it belongs to."""

    index: int  # in the file's (or the XML's synthesized) FeatureCollection
    feature: dict
    osm_id: str
    tags: dict
    prefix: str  # how messages name it: the OSM id, or features[i]
    part_of: str | None = None  # a building:part: the id (or name) of its outline, "" when none holds it
    parts: list = field(default_factory=list)  # an outline: the OsmFeatures of its parts

    @property
    def name(self) -> str:
        return display_name(self.tags, self.osm_id, self.index)


@dataclass
class OsmSource:
    """A file's building features, in the GeoJSON FeatureCollection they came in (or were made into)."""

    collection: dict
    features: list[OsmFeature]
    warnings: list[str]
    xml: bool = False

    def buildings_only(self) -> dict:
        """The collection with every feature that is not a building blanked out (indices kept, so
        a message about a position still names features[i] of the file)."""
        if self.collection.get("type") != "FeatureCollection":
            return self.collection
        keep = {f.index for f in self.features}
        blank = {"type": "Feature", "properties": {}, "geometry": None}
        return dict(self.collection, features=[f if i in keep else blank for i, f in enumerate(self.collection["features"])])


def read_source(path_or_dict, field_name: str = "path") -> OsmSource:
    """The building features of a GeoJSON object or file, or of an .osm XML file."""
    if isinstance(path_or_dict, (str, Path)) and _is_xml(Path(path_or_dict)):
        from aerotraj.world.osmxml import read_osm_xml

        collection, warnings = read_osm_xml(path_or_dict, field_name)
        return OsmSource(collection, *_building_features(collection, warnings, True), xml=True)
    from aerotraj.world.building import read_geojson

    data = read_geojson(path_or_dict, field_name)
    return OsmSource(data, *_building_features(data, [], False))


def _is_xml(p: Path) -> bool:
    if p.suffix.lower() in (".osm", ".xml"):
        return True
    if p.suffix.lower() in (".geojson", ".json") or not p.is_file():
        return False
    with open(p, "rb") as fh:
        return fh.read(64).lstrip().startswith(b"<")


def _building_features(data: dict, warnings: list, xml: bool) -> tuple[list[OsmFeature], list[str]]:
    if data.get("type") == "Feature":
        return [OsmFeature(0, data, feature_id(data), feature_tags(data), feature_id(data) or "feature")], warnings
    if data.get("type") is None and isinstance(data.get("elements"), list):
        raise InputError("type", None, "this is Overpass JSON (elements); export GeoJSON from overpass-turbo, or .osm XML")
    require(data.get("type") == "FeatureCollection", "type", data.get("type"), "must be 'Feature' or 'FeatureCollection'")
    feats = data.get("features")
    require(isinstance(feats, list) and len(feats) > 0, "features", _short(feats), "must be a non-empty list")
    tagged = any(isinstance(f, dict) and is_building(feature_tags(f)) for f in feats)
    out, others, points = [], 0, []
    for i, f in enumerate(feats):
        tags = feature_tags(f) if isinstance(f, dict) else {}
        oid = feature_id(f) if isinstance(f, dict) else ""
        if tagged and not is_building(tags):
            others += 1
            continue
        gtype = (f.get("geometry") or {}).get("type") if isinstance(f, dict) and isinstance(f.get("geometry"), dict) else None
        if tagged and gtype in ("Point", "MultiPoint"):
            points.append(oid or f"features[{i}]")
            continue
        out.append(OsmFeature(i, f, oid, tags, oid if _OSM_ID.match(oid) else f"features[{i}]"))
    if others:
        warnings.append(f"{others} feature{'s' * (others > 1)} without a building or building:part tag skipped")
    if points:
        warnings.append(f"{', '.join(points[:5])}{' ...' * (len(points) > 5)}: a building mapped as a point has no footprint; skipped")
    require(len(out) > 0, "features", f"{len(feats)} features", "holds no building with a footprint (Polygon, MultiPolygon or closed way)")
    return out, warnings


def polygons(feature: dict, prefix: str) -> list[tuple[list, str]]:
    """The lon/lat polygons of a building feature, each (rings, field of its coordinates):
    Polygon, MultiPolygon, or a closed LineString (a closed way exported as a line)."""
    geom = feature.get("geometry")
    g = f"{prefix}.geometry" if not _OSM_ID.match(prefix) else f"{prefix} geometry"
    require(isinstance(geom, dict), g, _short(geom), "must be a GeoJSON Polygon geometry")
    gtype, coords = geom.get("type"), geom.get("coordinates")
    require(isinstance(coords, list) and len(coords) >= 1, f"{g}.coordinates", _short(coords), "must be a list of rings")
    if gtype == "Polygon":
        return [(coords, f"{g}.coordinates")]
    if gtype == "MultiPolygon":
        require(all(isinstance(p, list) and p for p in coords), f"{g}.coordinates", _short(coords), "must be a list of polygons")
        return [(p, f"{g}.coordinates" if len(coords) == 1 else f"{g}.coordinates[{k}]") for k, p in enumerate(coords)]
    positions = all(isinstance(c, list) and c and all(isinstance(v, (int, float)) for v in c) for c in coords)
    if gtype == "LineString" and positions:
        closed = len(coords) >= 4 and coords[0] == coords[-1]
        require(closed, f"{g}.coordinates", _short(coords), "a LineString building must be a closed way (first position = last)")
        return [([coords], f"{g}.coordinates")]
    raise InputError(f"{g}.type", gtype, "must be 'Polygon', 'MultiPolygon' or a closed 'LineString'")


def link_parts(features: list[OsmFeature], rings_enu: dict[int, np.ndarray]) -> list[str]:
    """Mark each building:part with the outline that holds it (its representative point inside the
    outline), and each such outline with its parts. `rings_enu` maps a feature's index to its first
    outer ring in ENU metres (features without one are left out). Returns notes for the result."""
    import shapely

    outlines = [f for f in features if not is_part(f.tags) and f.index in rings_enu]
    polys = {}
    for f in outlines:
        p = shapely.Polygon(rings_enu[f.index])
        polys[f.index] = p if p.is_valid else p.buffer(0)
    notes = []
    for f in features:
        if not is_part(f.tags):
            continue
        f.part_of = ""
        if f.index not in rings_enu:
            continue
        pt = shapely.Polygon(rings_enu[f.index]).buffer(0).representative_point()
        inside = [o for o in outlines if polys[o.index].covers(pt)]
        if inside:
            o = min(inside, key=lambda o: polys[o.index].area)
            f.part_of = o.osm_id or o.name
            o.parts.append(f)
    for o in outlines:
        if o.parts:
            notes.append(f"{o.osm_id or o.name}: an outline of {len(o.parts)} building:part"
                         f"{'s' * (len(o.parts) > 1)} ({', '.join(p.osm_id or p.name for p in o.parts)}), read in its place")
    return notes


def select(features: list[OsmFeature], wanted) -> list[OsmFeature]:
    """The features that `wanted` (ids or names) names: an OSM id ("way/123"), its number ("123")
    when no other type has it, or a name; an outline with parts stands for its parts. None: every
    building (outlines with parts give way to their parts)."""
    modelled = [f for f in features if not f.parts]
    if wanted is None:
        return modelled
    wanted = [wanted] if isinstance(wanted, str) else list(wanted)
    chosen: list[OsmFeature] = []
    for w in wanted:
        w = str(w).strip()
        hits = [f for f in features if f.osm_id == w]
        if not hits and w.isdigit():
            hits = [f for f in features if _OSM_ID.match(f.osm_id) and f.osm_id.split("/")[1] == w]
            kinds = sorted({f.osm_id for f in hits})
            require(len(kinds) <= 1, "id", w, f"is ambiguous: {', '.join(kinds)}; give the type too")
        if not hits:
            hits = [f for f in features if f.name == w] or [f for f in features if f.name.lower() == w.lower()]
        if not hits:
            known = ", ".join(f"{f.osm_id or f.prefix} ({f.name})" if f.name != f.osm_id else f.osm_id for f in modelled[:12])
            raise InputError("id", w, f"matches no building in the file; it has {known}{' ...' * (len(modelled) > 12)}")
        for f in hits:
            for g in f.parts or [f]:
                if g not in chosen:
                    chosen.append(g)
    return chosen


def _short(v):
    s = repr(v)
    return v if len(s) <= 80 else s[:77] + "..."
