"""Buildings as CityJSON 2.0 (`buildings.city.json`): the format city-model and BIM tools read
(cjio, QGIS, FME, 3DCityDB, ninja).

Each building is one `Building` CityObject with two Solid geometries, both with semantic surfaces
(WallSurface, RoofSurface, GroundSurface): LOD "1", the footprint extruded to the height that
holds the LOD2 solid's volume, and LOD "2", the `aerotraj.model.lod2.Lod2` solid (walls, one roof
surface per roof face, the ground surface). Shared edges share vertices
(`aerotraj.world.mesh.indexed_rings`), so each shell is closed. A building of several parts
(`aerotraj.model.lod2.lod2_models`: models with a `parent`) is a `Building` without geometry whose
`children` are its parts, each a `BuildingPart` (`parents`: the building) with those two solids.

Coordinates are in the mission's projected CRS, by default the origin's UTM zone as the LAZ model
is (`aerotraj.model.io.projected_crs`), heights WGS84 ellipsoidal, integer-encoded at 1 mm with
`transform`; `metadata.referenceSystem` names the EPSG code as an OGC URL. Attributes:
measuredHeight (ground to the highest roof point, m), roofType (the CityGML 2.0 code list's code),
roofShape (OSM roof:shape), eaveHeight and roofHeight (m), footprintArea (m²), volume (m³), then
the model's `figures` (how it was made); a part's from its own base. The building of parts holds
measuredHeight (its ground to its highest roof point), roofShape (its parts', "+"-joined),
footprintArea (of their union) and the figures all its parts share.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from aerotraj.errors import require
from aerotraj.geo import LocalFrame
from aerotraj.atomic_file import write_text_atomically
from aerotraj.model.io import projected_crs
from aerotraj.model.lod2 import Lod2
from aerotraj.world.mesh import indexed_rings

VERSION = "2.0"
SCALE = 0.001  # m per integer vertex unit
SURFACES = {"wall": "WallSurface", "roof": "RoofSurface", "bottom": "GroundSurface"}
# CityGML 2.0 roofType code list (SIG3D): flat, monopitch, gabled, hipped, mansard (with or without
# hips: gambrel and mansard), pavilion (pyramidal).
ROOF_TYPE = {"flat": "1000", "skillion": "1010", "gabled": "1030", "hipped": "1040", "gambrel": "1060",
             "mansard": "1060", "pyramidal": "1070"}


def lod1(model: Lod2) -> Lod2:
    """The LOD1 block: the footprint up to `model.lod1_top`, a flat roof."""
    return Lod2(model.name, model.footprint, model.holes, model.base, [[0.0, 0.0, model.lod1_top]], "flat")


def attributes(model: Lod2) -> dict:
    """The CityObject's attributes (see the module docstring)."""
    top, eave = model.top, model.eave
    return {"measuredHeight": round(top - model.base, 3), "roofType": ROOF_TYPE[model.roof_shape], "roofShape": model.roof_shape,
            "eaveHeight": round(eave - model.base, 3), "roofHeight": round(top - eave, 3),
            "footprintArea": round(float(model.polygon.area), 2), "volume": round(model.volume, 2), **model.figures}


def building_attributes(parts: list[Lod2]) -> dict:
    """The attributes of the building whose parts are `parts` (see the module docstring)."""
    import shapely

    figures = {k: v for k, v in parts[0].figures.items() if all(k in p.figures and p.figures[k] == v for p in parts)}
    return {"measuredHeight": round(max(p.top for p in parts) - min(p.base for p in parts), 3),
            "roofShape": "+".join(dict.fromkeys(p.roof_shape for p in parts)),
            "footprintArea": round(float(shapely.union_all([p.polygon for p in parts]).area), 2), **figures}


def _solid(model: Lod2, lod: str, frame: LocalFrame, epsg: int, offset: int) -> tuple[dict, np.ndarray]:
    """A Solid geometry of `model`'s faces with vertex indices from `offset`, and its vertices (CRS)."""
    faces = model.faces()
    verts, rings = indexed_rings(faces)
    kinds = list(SURFACES)
    boundaries = [[[[int(i) + offset for i in r] for r in face_rings] for face_rings in rings]]
    semantics = {"surfaces": [{"type": SURFACES[k]} for k in kinds], "values": [[kinds.index(f.kind) for f in faces]]}
    return {"type": "Solid", "lod": lod, "boundaries": boundaries, "semantics": semantics}, frame.enu_to_crs(verts, epsg)


def _encode(geoms: list[dict], coords: np.ndarray) -> tuple[list, list]:
    """Integer vertices (unique) and translate; the geometries' indices remapped onto them, rings
    that rounding made repeat a vertex cleaned."""
    translate = np.floor(coords.min(axis=0)) if len(coords) else np.zeros(3)
    ints = np.round((coords - translate) / SCALE).astype(np.int64) if len(coords) else np.zeros((0, 3), np.int64)
    uniq, inv = np.unique(ints, axis=0, return_inverse=True)
    inv = inv.reshape(-1)
    for g in geoms:
        for shell in g["boundaries"]:
            for face in shell:
                for k, ring in enumerate(face):
                    r = [int(inv[i]) for i in ring]
                    r = [v for j, v in enumerate(r) if v != r[j - 1]]
                    require(len(r) >= 3, "vertices", f"a ring of {len(ring)} vertices", f"collapses at {SCALE} m resolution")
                    face[k] = r
    return uniq.tolist(), translate.tolist()


def city_json(models: list[Lod2], frame: LocalFrame, epsg: int | None = None, title: str = "aerotraj buildings") -> dict:
    """The CityJSON 2.0 object of `models` (ENU in `frame`; those with a `parent` its BuildingParts)."""
    names = [m.name for m in models] + list(dict.fromkeys(m.parent for m in models if m.parent is not None))
    require(len(set(names)) == len(names), "models", names, "building and part names must be unique (they are the CityObject ids)")
    code = projected_crs(frame, epsg).to_epsg()
    objects, geoms, coords, n = {}, [], [], 0
    for m in models:
        if m.parent is not None and m.parent not in objects:
            parts = [p for p in models if p.parent == m.parent]
            objects[m.parent] = {"type": "Building", "attributes": building_attributes(parts), "children": [p.name for p in parts]}
        geometry = []
        for lod, solid in (("1", lod1(m)), ("2", m)):
            g, v = _solid(solid, lod, frame, code, n)
            geometry.append(g)
            coords.append(v)
            n += len(v)
        geoms += geometry
        objects[m.name] = {"type": "Building", "attributes": attributes(m), "geometry": geometry}
        if m.parent is not None:
            objects[m.name] |= {"type": "BuildingPart", "parents": [m.parent]}
    allc = np.vstack(coords) if coords else np.zeros((0, 3))
    vertices, translate = _encode(geoms, allc)
    meta = {"referenceSystem": f"https://www.opengis.net/def/crs/EPSG/0/{code}", "title": title}
    if len(allc):
        meta["geographicalExtent"] = [round(float(x), 3) for x in (*allc.min(axis=0), *allc.max(axis=0))]
    return {"type": "CityJSON", "version": VERSION, "transform": {"scale": [SCALE] * 3, "translate": translate},
            "metadata": meta, "CityObjects": objects, "vertices": vertices}


def write_cityjson(path, models: list[Lod2], frame: LocalFrame, epsg: int | None = None, title: str = "aerotraj buildings") -> Path:
    """Write `models` as a CityJSON 2.0 file (written to a temporary file, then renamed into place)."""
    text = json.dumps(city_json(models, frame, epsg, title), separators=(",", ":"))
    return write_text_atomically(path, text)
