"""`PartedBuilding`: a building made of parts (OSM `building:part`), each a `Building` with its own
base, height and roof, side by side or stacked (a tower on a podium); its surface is the parts'
faces where no other part covers them.

A part's face is hidden where another part's solid lies just outside it: the wall two parts share,
the podium's roof under a tower standing on it, a tower's wall inside a podium it rises through.
Where two parts' faces coincide (one plane, the same side out), the earlier part's is kept. The
cuts are exact: a wall is cut in its own plane (along the wall, height) by the other part's roof
planes and base, a roof or an underside in plan by the other part's roof faces and base, so the
exposed pieces of neighbouring faces meet on the same lines. Each piece keeps its part's kind and
normal.

`PartedBuilding` answers what the planner, the clearance, the scene and the LiDAR simulation ask of
a `Building` (the footprint and courtyards of the parts' union, base, top, ridge, faces, mesh,
contains), so one collection flight covers every exposed face and keeps the stand-off from every
part. The parts' footprints must form one polygon (`connected_groups` splits those that do not).
Uses shapely for the polygon cuts.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from aerotraj.errors import require
from aerotraj.world.building import Building
from aerotraj.world.mesh import ROOF, WALL, SceneMesh, faces_to_mesh
from aerotraj.world.roofs import clip_halfplane
from aerotraj.world.solid import Face, bottom_face

_EPS = 1e-3  # m: how far outside a face another part is looked for (which side of a shared face it is on)
_PLANE_TOL = 1e-3  # m: faces of the same normal closer than this coincide
_SLIVER = 1e-3  # m: exposed pieces thinner than twice this are dropped


def _xy(face: Face):
    import shapely

    return shapely.Polygon(face.polygon[:, :2], [h[:, :2] for h in face.holes])


def _plane(face: Face) -> np.ndarray:
    """(a, b, c) of the plane z = a*x + b*y + c of a face that is not vertical."""
    n, o = face.normal, face.polygon[0]
    a, b = -n[0] / n[2], -n[1] / n[2]
    return np.array([a, b, o[2] - a * o[0] - b * o[1]])


def _where(region, abc: np.ndarray, strict: bool):
    """The part of a plan region where a*x + b*y + c > 0 (>= 0 unless `strict`); where the three
    coefficients make (nearly) a constant over the region, all of it or nothing by that constant."""
    import shapely

    x0, y0, x1, y1 = region.bounds
    a, b, c = abc
    if np.hypot(a, b) * np.hypot(x1 - x0, y1 - y0) < 1e-6:  # parallel planes: one side everywhere
        value = c + a * (x0 + x1) / 2 + b * (y0 + y1) / 2
        keep = value > _PLANE_TOL if strict else value > -_PLANE_TOL
        return region if keep else shapely.Polygon()
    box = np.array([[x0 - 1, y0 - 1], [x1 + 1, y0 - 1], [x1 + 1, y1 + 1], [x0 - 1, y1 + 1]])
    half = clip_halfplane(box, -a, -b, -c)
    return region.intersection(shapely.Polygon(half)) if len(half) else shapely.Polygon()


def _coincide(f: Face, g: Face) -> bool:
    return float(f.normal @ g.normal) > 1 - 1e-9 and abs(float((g.polygon[0] - f.polygon[0]) @ f.normal)) < _PLANE_TOL


def _in_plan(f: Face, i: int, parts: tuple[Building, ...]) -> list:
    """Plan regions of face `f` (a roof, or a bottom) of part `i` that the other parts cover."""
    own, z = _xy(f), _plane(f)
    up = f.normal[2] > 0
    hidden = []
    for j, q in enumerate(parts):
        if j == i or not q.polygon.intersects(own):
            continue
        above_base = z - [0.0, 0.0, q.base]  # z_f - q.base
        for g in q.roof_faces():
            region = own.intersection(_xy(g))
            if region.area <= 0:
                continue
            below_roof = _plane(g) - z  # z_g - z_f
            # Just above a roof: inside q when q.base <= z_f < z_g; just below a bottom: q.base < z_f <= z_g.
            region = _where(region, below_roof, strict=up)
            hidden.append(_where(region, above_base, strict=not up))
        if j < i:
            hidden += [_xy(g) for g in q.roof_faces() + [bottom_face(q.footprint, q.holes, q.base)] if _coincide(f, g)]
    return hidden


def _in_wall(f: Face, i: int, parts: tuple[Building, ...]) -> list:
    """(along, height) regions of wall `f` of part `i` that the other parts cover: each other part's
    section under each of its roof faces, along the stretches of the wall that have it just outside."""
    import shapely

    p0, p1 = f.polygon[0, :2], f.polygon[1, :2]
    d = (p1 - p0) / np.linalg.norm(p1 - p0)
    out = f.normal[:2] * _EPS
    line = shapely.LineString([p0, p1])
    hidden = []
    for j, q in enumerate(parts):
        if j == i or not q.polygon.intersects(line):
            continue
        for g in q.roof_faces():
            region = _xy(g)
            inter = line.intersection(region)
            if inter.length <= 0:
                continue
            ring = np.vstack([np.asarray(r.coords) for r in [region.exterior, *region.interiors]])
            rel = ring - p0
            on = np.abs(rel[:, 0] * d[1] - rel[:, 1] * d[0]) < 1e-9
            for seg in shapely.get_parts(inter):
                if seg.geom_type != "LineString" or seg.length <= 0:
                    continue
                us = (np.asarray(seg.coords) - p0) @ d
                lo, hi = us.min(), us.max()
                cuts = rel[on] @ d
                us = np.unique(np.concatenate([[lo, hi], cuts[(cuts > lo) & (cuts < hi)]]))
                a, b, c = _plane(g)
                for u0, u1 in zip(us[:-1], us[1:]):
                    mid = p0 + d * (u0 + u1) / 2 + out
                    if u1 - u0 <= 1e-9 or not shapely.contains_xy(region, *mid):
                        continue
                    z0, z1 = (a * (p0[0] + d[0] * u) + b * (p0[1] + d[1] * u) + c for u in (u0, u1))
                    hidden.append(shapely.Polygon([(u0, q.base), (u1, q.base), (u1, z1), (u0, z0)]))
        if j < i:
            hidden += [shapely.Polygon(np.column_stack([(g.polygon[:, :2] - p0) @ d, g.polygon[:, 2]]))
                       for g in q.wall_faces() if _coincide(f, g)]
    return hidden


def _pieces(region, lift, normal: np.ndarray, kind: str) -> list[Face]:
    """The polygons of a 2D region (dropping slivers) lifted into faces."""
    import shapely
    from shapely.geometry.polygon import orient

    faces = []
    for g in shapely.get_parts(region):
        if g.geom_type != "Polygon" or g.buffer(-_SLIVER).is_empty:
            continue
        g = orient(g, 1.0)
        faces.append(Face(lift(np.asarray(g.exterior.coords)[:-1]), normal, kind,
                          tuple(lift(np.asarray(r.coords)[:-1]) for r in g.interiors)))
    return faces


def exposed(f: Face, i: int, parts: tuple[Building, ...]) -> list[Face]:
    """The pieces of face `f` of part `i` that no other part covers (`f` itself when none does)."""
    import shapely

    if f.kind == "wall":
        p0 = f.polygon[0, :2]
        d = (f.polygon[1, :2] - p0) / np.linalg.norm(f.polygon[1, :2] - p0)
        hidden = _in_wall(f, i, parts)
        own = shapely.Polygon(np.column_stack([(f.polygon[:, :2] - p0) @ d, f.polygon[:, 2]]))
        lift = lambda uz: np.column_stack([p0 + uz[:, :1] * d, uz[:, 1]])  # noqa: E731
    else:
        hidden = _in_plan(f, i, parts)
        own, (a, b, c) = _xy(f), _plane(f)
        lift = lambda xy: np.column_stack([xy, xy @ [a, b] + c])  # noqa: E731
    hidden = [h for h in hidden if not h.is_empty and h.area > 0]
    if not hidden:
        return [f]
    left = own.difference(shapely.union_all(hidden))
    if f.kind != "wall" and f.normal[2] < 0:  # rings seen from below: CCW from outside is CW in plan
        return [Face(p.polygon[::-1], p.normal, p.kind, tuple(h[::-1] for h in p.holes)) for p in _pieces(left, lift, f.normal, f.kind)]
    return _pieces(left, lift, f.normal, f.kind)


def surface(parts: tuple[Building, ...], own: int | None = None) -> list[tuple[int, Face]]:
    """(part index, exposed face) of the first `own` parts (all by default), the others hiding what
    they cover: walls, roofs, then bottoms."""
    out = []
    for kind in ("wall", "roof", "bottom"):
        for i, p in enumerate(parts[:own]):
            faces = p.wall_faces() if kind == "wall" else p.roof_faces() if kind == "roof" else [p.bottom_face()]
            out += [(i, piece) for f in faces for piece in exposed(f, i, parts)]
    return out


@dataclass(frozen=True, eq=False)
class PartedBuilding:
    """A building of several parts (each a `Building`, own base, height and roof); see the module."""

    name: str
    parts: tuple
    osm_id: str = ""  # the OpenStreetMap outline it was read from, "" when none

    part_of = None  # a building, not a part (as `Building.part_of` tells them apart)

    def __post_init__(self):
        import shapely

        object.__setattr__(self, "parts", tuple(self.parts))
        require(len(self.parts) >= 1 and all(isinstance(p, Building) for p in self.parts), "parts",
                len(self.parts), "needs at least one Building")
        union = shapely.union_all([p.polygon for p in self.parts])
        require(union.geom_type == "Polygon", "parts", [p.osm_id or p.name for p in self.parts],
                f"must touch or overlap (their footprints' union is {len(shapely.get_parts(union))} polygons); "
                "see aerotraj.world.parts.connected_groups")
        object.__setattr__(self, "polygon", shapely.geometry.polygon.orient(union, 1.0))

    @property
    def footprint(self) -> np.ndarray:
        """(M,2) the union's outer ring, CCW."""
        return np.asarray(self.polygon.exterior.coords)[:-1]

    @property
    def holes(self) -> tuple:
        """The union's courtyards, clockwise."""
        return tuple(np.asarray(r.coords)[:-1] for r in self.polygon.interiors)

    @property
    def base(self) -> float:
        return min(p.base for p in self.parts)

    @property
    def top(self) -> float:
        return max(p.top for p in self.parts)

    @property
    def height(self) -> float:
        return self.top - self.base

    @property
    def roof_shape(self) -> str:
        """The parts' roof shapes, "+"-joined in order of first appearance ("flat", "flat+gabled")."""
        return "+".join(dict.fromkeys(p.roof_shape for p in self.parts))

    @property
    def ridge(self) -> float:
        """The roof tour's dominant direction: the ridge of the part with the largest footprint."""
        return max(self.parts, key=lambda p: p.polygon.area).ridge

    @cached_property
    def _surface(self) -> list[tuple[int, Face]]:
        return surface(self.parts)

    def wall_faces(self) -> list[Face]:
        return [f for _, f in self._surface if f.kind == "wall"]

    def roof_faces(self) -> list[Face]:
        return [f for _, f in self._surface if f.kind == "roof"]

    def faces(self) -> list[Face]:
        """Exposed walls then exposed roof faces (no bottoms), as `Building.faces`."""
        return self.wall_faces() + self.roof_faces()

    def undersides(self) -> list[Face]:
        """Exposed bottoms of parts raised above the building's ground (an overhang's underside)."""
        return [f for _, f in self._surface if f.kind == "bottom" and f.polygon[0, 2] > self.base + _PLANE_TOL]

    def part_faces(self) -> list[list[Face]]:
        """Each part's exposed walls and roof faces (those of `faces()`), in the parts' order."""
        return [[f for j, f in self._surface if j == i and f.kind != "bottom"] for i in range(len(self.parts))]

    def to_geojson_features(self, frame) -> list[dict]:
        """The outline (the parts' union, `building`, its top as `height`) and each part
        (`building:part`) as GeoJSON Features in `frame`, read back as this building."""
        outline = Building(self.name, self.footprint, self.height, base=self.base, holes=self.holes, osm_id=self.osm_id)
        return [outline.to_geojson_feature(frame)] + [replace(p, part_of=self.osm_id).to_geojson_feature(frame) for p in self.parts]

    def mesh(self) -> SceneMesh:
        """Closed triangle mesh of the exposed surface, labels WALL / ROOF (bottoms labelled WALL)."""
        faces = [f for _, f in self._surface]
        return faces_to_mesh(faces, [ROOF if f.kind == "roof" else WALL for f in faces])

    def roof_z(self, x, y) -> np.ndarray:
        """Height of the building's top surface above (x, y): the highest part's roof there (-inf off every part)."""
        import shapely

        x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
        z = np.full(x.shape, -np.inf)
        for p in self.parts:
            on = shapely.intersects_xy(p.polygon, x, y)
            z[on] = np.maximum(z[on], p.roof_z(x[on], y[on]))
        return z

    def contains(self, points: np.ndarray, margin: float = 1e-6) -> np.ndarray:
        """Points strictly inside a part (deeper than `margin`)."""
        pts = np.asarray(points, float).reshape(-1, 3)
        return np.logical_or.reduce([p.contains(pts, margin) for p in self.parts])

    def map_parts(self, f) -> PartedBuilding:
        """The building with each part `p` made `f(p)` (moved, scaled, turned)."""
        return PartedBuilding(self.name, tuple(map(f, self.parts)), self.osm_id)

    def moved(self, dx: float, dy: float) -> PartedBuilding:
        """The same building shifted by (dx, dy) metres."""
        return self.map_parts(lambda p: p.moved(dx, dy))


def connected_groups(parts: list[Building]) -> list[list[Building]]:
    """The parts in groups whose footprints touch or overlap (each group one polygon), in order."""
    from scipy.sparse.csgraph import connected_components

    n = len(parts)
    touch = np.array([[parts[a].polygon.intersects(parts[b].polygon) for b in range(n)] for a in range(n)])
    _, label = connected_components(touch, directed=False)
    return [[p for p, lab in zip(parts, label) if lab == k] for k in dict.fromkeys(label)]


def join_parts(buildings: list, features: list, chosen: list, warnings: list) -> list:
    """`buildings` as read from the `chosen` OsmFeatures of a file (`features`: all of them), with
    the parts of each outline whose parts were all chosen made one `PartedBuilding` named after the
    outline, in the place of its first part; parts in separate groups (`connected_groups`) make one
    building each, named "<outline> #k", and a warning says so."""
    picked = {id(f) for f in chosen}
    whole = {o.osm_id or o.name: o for o in features if o.parts and all(id(p) in picked for p in o.parts)}
    groups: dict[str, list] = {}
    order: list = []
    for b in buildings:
        if b.part_of in whole:
            if b.part_of not in groups:
                groups[b.part_of] = []
                order.append(b.part_of)
            groups[b.part_of].append(b)
        else:
            order.append(b)
    out = []
    for item in order:
        if not isinstance(item, str):
            out.append(item)
            continue
        outline, found = whole[item], connected_groups(groups[item])
        if len(found) > 1:
            warnings.append(f"{item}: its parts' footprints make {len(found)} separate groups, each read as a building")
        out += [PartedBuilding(outline.name if len(found) == 1 else f"{outline.name} #{k + 1}", tuple(g), outline.osm_id)
                for k, g in enumerate(found)]
    return out
