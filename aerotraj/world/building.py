"""`Building`: a footprint, an eave height and an OpenStreetMap roof shape -> planar faces, a watertight mesh.

Uses shapely, pyproj through `LocalFrame` (GeoJSON lon/lat <-> ENU), the roof envelope in `roofs.py`
(convex footprints) and the straight skeleton in `skeleton.py` (L, T, U shapes, courtyards). The
surface is planar polygons (walls, roof faces, the bottom: `solid.py`); `mesh.faces_to_mesh`
triangulates them. A `Building` is a building of one part, itself: it answers `parts`,
`part_faces`, `undersides`, `map_parts` and `to_geojson_features` as a
`aerotraj.world.parts.PartedBuilding` does, so callers need not tell the two apart.

Files follow OSM tagging, read by `aerotraj.world.osm` (units, levels, roof shapes and their
fallbacks, .osm XML, overpass-turbo GeoJSON, building parts): `height` is the total height from the
ground to the top of the roof, `min_height` lifts the walls' bottom (it becomes `base`),
`roof:height` is the roof's own height, `roof:direction` (degrees clockwise from north) is the
direction the roof faces, i.e. downhill, perpendicular to the ridge; `roof:orientation=across`
turns the default ridge (along the footprint's longest side) by 90 degrees. `ridge_direction` is the
ENU angle (from east, counter-clockwise) of the ridge; for a skillion the roof falls towards the
right of that direction (its high edge is on the left).

A file's buildings are placed in the file's own mission frame (`aerotraj.geo.frame_for_geojson`,
at its centroid) unless the caller gives the frame of a mission they belong to; `read_buildings`
returns that frame beside them so that everything made from them is exported in it, and the
warnings of what it read in a documented fallback or skipped.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import NamedTuple

import numpy as np

from aerotraj.errors import InputError, require
from aerotraj.geo import LocalFrame, frame_for_geojson, position_problem
from aerotraj.limits import check_footprint, check_height
from aerotraj.world.mesh import ROOF, WALL, SceneMesh, faces_to_mesh
from aerotraj.world.roofs import roof_planes
from aerotraj.world.skeleton import free_roof, roof_height_at
from aerotraj.world.solid import VERTEX_TOL, Face, bottom_face, default_ridge, solid_faces

ROOF_SHAPES = ("flat", "gabled", "hipped", "pyramidal", "skillion", "gambrel", "mansard")  # OSM roof:shape
_SYMMETRIC = ("gabled", "gambrel")  # ridge direction only matters modulo pi


def _ring(points, field_name: str, dedupe: bool = True) -> np.ndarray:
    """(M,2) float ring without a repeated closing vertex; >= 3 finite points (distinct in metres
    when `dedupe`; lon/lat rings are deduplicated after projection)."""
    try:
        arr = np.asarray(points, dtype=float)
    except (TypeError, ValueError):
        raise InputError(field_name, points, "must be a list of [x, y] coordinate pairs") from None
    require(arr.ndim == 2 and arr.shape[1] >= 2, field_name, points, "must be a list of [x, y] coordinate pairs")
    arr = arr[:, :2]
    if not np.all(np.isfinite(arr)):
        raise InputError(field_name, "NaN/inf in coordinates", "must be finite (no NaN or inf)")
    if len(arr) > 1 and np.array_equal(arr[0], arr[-1]):
        arr = arr[:-1]
    if dedupe:
        arr = arr[np.linalg.norm(arr - np.roll(arr, -1, axis=0), axis=1) > VERTEX_TOL]
    require(len(arr) >= 3, field_name, points.tolist() if isinstance(points, np.ndarray) else points, "needs at least 3 distinct points")
    return arr


def _signed_area(ring: np.ndarray) -> float:
    x, y = ring[:, 0], ring[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


@dataclass(frozen=True, eq=False)
class Building:
    """A building: footprint (CCW), walls from `base` to the roof, roof per OSM `roof:shape`."""

    name: str
    footprint: np.ndarray  # (M,2) ENU metres, CCW, no repeated closing vertex
    height: float  # eave height above `base` (top of the walls), > 0
    roof_shape: str = "flat"
    roof_height: float = 0.0  # ridge/apex height above the eave (0 for flat)
    ridge_direction: float | None = None  # rad from east CCW; None = along the min. rotated rectangle's long side
    base: float = 0.0  # ground elevation under the building
    holes: tuple = ()  # courtyards: (H,2) rings, stored clockwise
    osm_id: str = ""  # the OpenStreetMap object it was read from ("way/123"), "" when none
    part_of: str | None = None  # a building:part: the id of the outline holding it ("" if none); None: a building

    def __post_init__(self):
        from shapely.geometry import Polygon
        from shapely.validation import explain_validity

        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731  (frozen dataclass)
        require(isinstance(self.name, str), "name", self.name, "must be a string")
        require(isinstance(self.osm_id, str), "osm_id", self.osm_id, "must be a string")
        require(self.part_of is None or isinstance(self.part_of, str), "part_of", self.part_of, "must be None or a string")
        fp = _ring(self.footprint, "footprint")
        set_("footprint", fp if _signed_area(fp) > 0 else fp[::-1].copy())
        holes = []
        for k, h in enumerate(self.holes):
            r = _ring(h, f"holes[{k}]")
            holes.append(r if _signed_area(r) < 0 else r[::-1].copy())
        set_("holes", tuple(holes))
        poly = Polygon(self.footprint, self.holes)
        require(poly.is_valid, "footprint", self.footprint.round(3).tolist(), f"must be a simple polygon ({explain_validity(poly)})")
        for k in ("height", "roof_height", "base"):
            v = getattr(self, k)
            require(isinstance(v, (int, float, np.number)) and math.isfinite(v), k, v, "must be a finite number")
            set_(k, float(v))
        require(self.height > 0, "height", self.height, "eave height must be > 0 m")
        require(self.roof_height >= 0, "roof_height", self.roof_height, "must be >= 0 m")
        require(self.roof_shape in ROOF_SHAPES, "roof_shape", self.roof_shape, f"must be one of {list(ROOF_SHAPES)}")
        if self.roof_shape == "flat":
            require(self.roof_height == 0, "roof_height", self.roof_height, "must be 0 for a flat roof")
        else:
            require(self.roof_height > 0, "roof_height", self.roof_height, f"must be > 0 m for a {self.roof_shape} roof")
        if self.ridge_direction is not None:
            r = self.ridge_direction
            require(isinstance(r, (int, float, np.number)) and math.isfinite(r), "ridge_direction", r, "must be a finite angle in radians or None")
            period = math.pi if self.roof_shape in _SYMMETRIC else 2 * math.pi
            set_("ridge_direction", float(r) % period)
        free = self.roof_shape not in ("flat", "skillion") and (bool(self.holes) or poly.convex_hull.area - poly.area > 1e-6 * poly.area)
        set_("free_faces", free_roof(self.roof_shape, self.footprint, self.holes, self.eave, self.roof_height, self.ridge_direction) if free else None)

    # --- geometry -------------------------------------------------------------------------
    @property
    def top(self) -> float:
        return self.base + self.height + self.roof_height

    @property
    def eave(self) -> float:
        """Absolute z of the top of the walls."""
        return self.base + self.height

    @cached_property
    def ridge(self) -> float:
        """Ridge direction in use (rad): the given one or the long side of the min. rotated rectangle."""
        if self.ridge_direction is not None:
            return self.ridge_direction
        return default_ridge(self.footprint)

    @cached_property
    def polygon(self):
        from shapely.geometry import Polygon

        return Polygon(self.footprint, self.holes)

    @cached_property
    def planes(self) -> np.ndarray:
        """(P,3) planes z = a*x + b*y + c whose lower envelope is the roof; for `free_faces` one per face (not their envelope)."""
        if self.roof_shape == "flat":
            return np.array([[0.0, 0.0, self.eave]])
        if self.free_faces is not None:
            return np.array([f.plane for f in self.free_faces])
        return roof_planes(self.roof_shape, self.footprint, self.eave, self.roof_height, self.ridge)

    def roof_z(self, x, y) -> np.ndarray:
        """Height of the roof above (x, y), also outside the footprint (the envelope; or the nearest of `free_faces`)."""
        if self.free_faces is not None:
            return roof_height_at(self.free_faces, x, y)
        x, y = np.asarray(x, float), np.asarray(y, float)
        p = self.planes
        z = p[:, 0] * x[..., None] + p[:, 1] * y[..., None] + p[:, 2]
        z = z.min(axis=-1)
        return np.minimum(z, self.eave + self.roof_height) if self.roof_shape == "mansard" else z

    @cached_property
    def _faces(self) -> tuple[list[Face], list[Face]]:
        return solid_faces(self.footprint, self.holes, self.base, self.planes, self.free_faces)

    def wall_faces(self) -> list[Face]:
        return list(self._faces[0])

    def roof_faces(self) -> list[Face]:
        return list(self._faces[1])

    def faces(self) -> list[Face]:
        """Walls (vertical; gable walls reach the ridge) then roof faces; not the bottom."""
        return self.wall_faces() + self.roof_faces()

    def bottom_face(self) -> Face:
        return bottom_face(self.footprint, self.holes, self.base)

    def mesh(self) -> SceneMesh:
        """Closed (watertight) triangle mesh, labels WALL / ROOF (the bottom is labelled WALL)."""
        faces = self.faces() + [self.bottom_face()]
        return faces_to_mesh(faces, [ROOF if f.kind == "roof" else WALL for f in faces])

    def contains(self, points: np.ndarray, margin: float = 1e-6) -> np.ndarray:
        """Points strictly inside the solid (deeper than `margin`)."""
        import shapely

        pts = np.asarray(points, float).reshape(-1, 3)
        inner = self.polygon.buffer(-margin)
        inside = shapely.contains_xy(inner, pts[:, 0], pts[:, 1])
        return inside & (pts[:, 2] > self.base + margin) & (pts[:, 2] < self.roof_z(pts[:, 0], pts[:, 1]) - margin)

    # --- as a building of parts (what `aerotraj.world.parts.PartedBuilding` answers too) ---------
    @property
    def parts(self) -> tuple[Building]:
        """Its parts: itself alone."""
        return (self,)

    def part_faces(self) -> list[list[Face]]:
        """Each part's exposed walls and roof faces: its `faces()`."""
        return [self.faces()]

    def undersides(self) -> list[Face]:
        """Exposed bottoms above the building's ground: none (it stands on `base`)."""
        return []

    def map_parts(self, f) -> Building:
        """The building with each part `p` made `f(p)`: here `f(self)`."""
        return f(self)

    def moved(self, dx: float, dy: float) -> Building:
        """The same building shifted by (dx, dy) metres."""
        return replace(self, footprint=self.footprint + [dx, dy], holes=tuple(h + [dx, dy] for h in self.holes))

    # --- GeoJSON ---------------------------------------------------------------------------
    @classmethod
    def from_geojson_feature(cls, feature: dict, frame: LocalFrame, index: int = 0, prefix: str | None = None,
                             warnings: list | None = None) -> Building:
        """Building from a GeoJSON Feature (one Polygon in lon/lat, OSM tags in properties) in
        `frame`, which it must lie within MAX_AREA_RADIUS of; `warnings` collects the fallbacks."""
        buildings = buildings_from_feature(feature, frame, index, prefix, warnings)
        require(len(buildings) == 1, f"{prefix or f'features[{index}]'}.geometry.coordinates", f"{len(buildings)} polygons",
                "must be one polygon (read_buildings reads each polygon of a MultiPolygon as a building)")
        return buildings[0]

    def to_geojson_feature(self, frame: LocalFrame) -> dict:
        """The building as a GeoJSON Feature: its ENU footprint in `frame` as [lon, lat, alt] (the
        frame's ground height, so the file's own frame is `frame` again), OSM tags."""
        def lonlat(ring):
            lat, lon, alt = frame.to_wgs84(np.column_stack([ring, np.zeros(len(ring))]))
            pts = [[float(a), float(b), round(float(c), 3)] for a, b, c in zip(lon, lat, alt)]
            return pts + pts[:1]

        kind = "building" if self.part_of is None else "building:part"
        props = {"name": self.name, kind: "yes", "height": round(self.top, 6), "roof:shape": self.roof_shape}
        if self.base:
            props["min_height"] = self.base
        if self.roof_shape != "flat":
            props["roof:height"] = self.roof_height
            if self.ridge_direction is not None:
                props["roof:direction"] = (180.0 - math.degrees(self.ridge_direction)) % 360.0
        return {
            "type": "Feature",
            **({"id": self.osm_id} if self.osm_id else {}),
            "properties": props,
            "geometry": {"type": "Polygon", "coordinates": [lonlat(self.footprint)] + [lonlat(h) for h in self.holes]},
        }

    def to_geojson_features(self, frame: LocalFrame) -> list[dict]:
        """Its Features (one), as `PartedBuilding.to_geojson_features` gives an outline's and its parts'."""
        return [self.to_geojson_feature(frame)]


def _short(v):
    s = repr(v)
    return v if len(s) <= 80 else s[:77] + "..."


def buildings_from_feature(feature: dict, frame: LocalFrame, index: int = 0, prefix: str | None = None,
                           warnings: list | None = None, part_of: str | None = None, default_height: float | None = None) -> list[Building]:
    """The buildings of one GeoJSON Feature in `frame`: one per polygon of a Polygon, MultiPolygon or
    closed LineString, heights and roof from its OSM tags (`aerotraj.world.osm.building_shape`, with
    its `default_height`).
    Messages name the feature by its OSM id ("way/123 height") or by `prefix` / features[index];
    `warnings` collects the documented fallbacks; `part_of` marks a building:part."""
    from aerotraj.world import osm

    oid = osm.feature_id(feature) if isinstance(feature, dict) else ""
    pre = prefix if prefix is not None else (oid if osm._OSM_ID.match(oid) else f"features[{index}]")
    require(isinstance(feature, dict) and feature.get("type") == "Feature", pre, _short(feature), "must be a GeoJSON Feature object")
    props = feature.get("properties")
    require(props is None or isinstance(props, dict), f"{pre}.properties", _short(props), "must be an object")
    tags = osm.feature_tags(feature)
    by_id = osm._OSM_ID.match(pre) is not None
    field_of = (lambda k: f"{pre} {k}") if by_id else (lambda k: f"{pre}.properties.{k}")  # noqa: E731
    if part_of is None and osm.is_part(tags):
        part_of = ""
    parts = osm.polygons(feature, pre)
    base_name = osm.display_name(tags, oid, index)
    who = oid or pre
    out = []
    for n, (coords, gfield) in enumerate(parts):
        rings = _project_rings(coords, gfield, frame)
        shape = osm.building_shape(tags, _ring(rings[0], f"{gfield}[0]"), field_of, default_height)
        check_height(shape.height + shape.roof_height, field_of("height"))
        notes = [f"{who}: {w}" for w in shape.warnings]
        ridge = None
        if shape.roof_direction is not None:
            ridge = math.pi - math.radians(shape.roof_direction)
        elif shape.across:
            ridge = default_ridge(_ring(rings[0], f"{gfield}[0]")) + math.pi / 2
        name = base_name if len(parts) == 1 else f"{base_name} #{n + 1}"
        fields = {"footprint": gfield, "holes": gfield, "height": field_of("height"), "roof_shape": field_of("roof:shape"),
                  "roof_height": field_of("roof:height"), "ridge_direction": field_of("roof:direction"),
                  "base": field_of("min_height"), "name": field_of("name")}
        args = dict(name=str(name), footprint=rings[0], holes=tuple(rings[1:]), base=shape.base, osm_id=oid, part_of=part_of)
        try:
            try:
                b = Building(height=shape.height, roof_shape=shape.roof_shape, roof_height=shape.roof_height, ridge_direction=ridge, **args)
            except InputError as e:
                if e.field != "roof_shape" or shape.roof_shape == "flat":
                    raise
                # The roof model does not take this footprint (yet): the flat box around the roof.
                b = Building(height=shape.height + shape.roof_height, **args)
                notes.append(f"{who}: roof:shape={shape.roof_shape} on this footprint is not modelled ({e.limit.split(';')[0]}): "
                             f"flat roof at the total height {shape.top:g} m (a box around the real roof)")
        except InputError as e:
            key = e.field.split("[")[0]
            raise InputError(fields.get(key, f"{pre} {key}" if by_id else f"{pre}.{key}"), e.value, e.limit) from None
        if warnings is not None:
            warnings.extend(notes)
        out.append(b)
    return out


def _project_rings(coords, gfield: str, frame: LocalFrame) -> list[np.ndarray]:
    """A polygon's lon/lat rings in ENU metres of `frame`, which they must lie within MAX_AREA_RADIUS
    of, within the footprint limits (`aerotraj.limits`)."""
    require(isinstance(coords, list) and len(coords) >= 1, gfield, _short(coords), "must be a list of rings")
    rings = []
    for k, r in enumerate(coords):
        ll = _ring(r, f"{gfield}[{k}]", dedupe=False)
        problem = next(filter(None, map(position_problem, ll.tolist())), None)
        require(problem is None, f"{gfield}[{k}]", _short(r), problem)
        rings.append(frame.enu_near(ll[:, 0], ll[:, 1], f"{gfield}[{k}]"))
    check_footprint(rings, gfield)
    return rings


class _BuildingsInFrame(NamedTuple):
    buildings: list[Building]
    frame: LocalFrame


class GeoBuildings(_BuildingsInFrame):
    """Buildings read from a file and the mission frame their ENU coordinates are in; unpacks as
    `buildings, frame`. `warnings`: one line per thing read in a documented fallback or skipped."""

    def __new__(cls, buildings, frame, warnings=()):
        self = super().__new__(cls, buildings, frame)
        self.warnings = list(warnings)
        return self


def read_geojson(path_or_dict, field: str = "path") -> dict:
    """A GeoJSON object from a dict, or from a file (str or Path); InputError if it is neither."""
    if isinstance(path_or_dict, (str, Path)):
        p = Path(path_or_dict)
        require(p.is_file(), field, str(p), "GeoJSON file does not exist")
        try:
            data = json.loads(p.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise InputError(field, str(p), f"is not valid JSON ({e})") from None
    else:
        data = path_or_dict
    require(isinstance(data, dict), "geojson", _short(data), "must be a GeoJSON object")
    return data


def read_buildings(path_or_dict, frame: LocalFrame | None = None, select=None, each_part: bool = False,
                   default_height: float | None = None) -> GeoBuildings:
    """Buildings from a GeoJSON Feature or FeatureCollection (a dict, or a file as str or Path) or an
    .osm XML file, in `frame`, or when None in the file's own frame at its centroid. `select`: ids
    or names (`aerotraj.world.osm.select`); only those are read, so another building's bad tag does
    not stop them. Outlines holding building:part ways are read as their parts, together one
    `aerotraj.world.parts.PartedBuilding` named after the outline (`each_part`: each its own building);
    the outline's rest outside its parts is one more part (`aerotraj.world.osmrest`). `default_height`:
    the total height of a building with neither height nor building:levels (each one warned of), else
    such a building is an error naming it."""
    from aerotraj.world import osm, parts
    from aerotraj.world.osmrest import outline_rests

    src = osm.read_source(path_or_dict)
    if frame is None:  # at the buildings' centroid (a street or a shop in the same file does not move it)
        frame = frame_for_geojson(src.buildings_only(), "osm" if src.xml else "geojson", ordered=src.xml)
    warnings = list(src.warnings)
    if any(osm.is_part(f.tags) for f in src.features):
        warnings += osm.link_parts(src.features, _outer_rings(src.features, frame))
        warnings += outline_rests(src.features, frame)
    chosen = osm.select(src.features, select)
    buildings = [b for f in chosen for b in buildings_from_feature(f.feature, frame, f.index, f.prefix, warnings, f.part_of, default_height)]
    return GeoBuildings(buildings if each_part else parts.join_parts(buildings, src.features, chosen, warnings), frame, warnings)


def _outer_rings(features, frame: LocalFrame) -> dict[int, np.ndarray]:
    """Each feature's first outer ring in ENU (geometry only, for telling parts from outlines);
    a feature whose geometry is bad is left out here and reported when it is read."""
    from aerotraj.world import osm

    out = {}
    for f in features:
        try:
            coords = osm.polygons(f.feature, f.prefix)[0][0]
            ll = _ring(coords[0], "ring", dedupe=False)
            out[f.index] = _ring(frame.to_enu(ll[:, 1], ll[:, 0], np.full(len(ll), frame.alt0))[:, :2], "ring")
        except (InputError, TypeError, ValueError, IndexError):
            continue
    return out


def load_buildings(path_or_dict, frame: LocalFrame | None = None) -> list[Building]:
    """The buildings of `read_buildings`, for a caller that knows the frame (or needs none)."""
    return read_buildings(path_or_dict, frame).buildings
