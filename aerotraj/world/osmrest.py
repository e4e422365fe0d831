"""The rest of an OSM outline that its `building:part` ways leave uncovered, read as a part of its own.

Simple 3D Buildings reads an outline's parts in its place and expects them to cover it, but a part
is often mapped for one wing or one raised piece only (a bridge at 10-18 m drawn inside an office
block's outline at 0-18 m). Reading the parts alone would then lose the rest of the volume, and a
flight planned around the parts would cross it; so the outline less its parts (drawing gaps
narrower than `MIN_WIDTH` or smaller than `MIN_AREA` left out) becomes one more part with the
outline's own tags (height, levels, roof), named "<outline>, outside its parts". A note says so.
"""

from __future__ import annotations

import numpy as np

from aerotraj.world.osm import OsmFeature, polygons

MIN_AREA = 1.0  # m²: less of an outline outside its parts is a drawing gap, not a volume
MIN_WIDTH = 0.5  # m: slivers narrower than this along the parts' edges are drawing gaps


def _polygon(feature: dict, prefix: str):
    """The feature's (multi)polygon in lon/lat, or None if its geometry does not read (reported when
    the feature itself is read)."""
    import shapely

    try:
        polys = []
        for rings, _ in polygons(feature, prefix):
            lonlat = [np.asarray(r, float)[:, :2] for r in rings]
            polys.append(shapely.make_valid(shapely.Polygon(lonlat[0], lonlat[1:])))
        return shapely.union_all(polys)
    except Exception:  # noqa: BLE001 - any malformed geometry: its own reading names the problem
        return None


def _opened_area(piece, frame) -> float:
    """m² of a lon/lat polygon in `frame` once slivers narrower than MIN_WIDTH are taken off."""
    import shapely

    enu = lambda ring: frame.to_enu(np.asarray(ring.coords)[:, 1], np.asarray(ring.coords)[:, 0], np.zeros(len(ring.coords)))[:, :2]  # noqa: E731
    p = shapely.Polygon(enu(piece.exterior), [enu(h) for h in piece.interiors])
    return float(p.buffer(-MIN_WIDTH / 2, join_style="mitre").buffer(MIN_WIDTH / 2, join_style="mitre").area)


def outline_rests(features: list[OsmFeature], frame) -> list[str]:
    """For each outline with parts (`osm.link_parts` run first) that they do not cover, one more
    OsmFeature for the rest, added to the outline's parts and to `features`; returns the notes."""
    import shapely

    notes = []
    for o in [f for f in features if f.parts]:
        outline = _polygon(o.feature, o.prefix)
        covered = [p for p in (_polygon(f.feature, f.prefix) for f in o.parts) if p is not None]
        if outline is None or not covered:
            continue
        rest = outline.difference(shapely.union_all(covered))  # in lon/lat: the pieces keep the parts' own vertices
        pieces = [(p, a) for p in shapely.get_parts(rest) if isinstance(p, shapely.Polygon) and (a := _opened_area(p, frame)) >= MIN_AREA]
        if not pieces:
            continue
        geom = [[np.asarray(r.coords).tolist() for r in (p.exterior, *p.interiors)] for p, _ in pieces]
        name = f"{o.name}, outside its parts"
        feature = {"type": "Feature", "id": o.osm_id or None, "properties": {**o.tags, "name": name},
                   "geometry": {"type": "Polygon", "coordinates": geom[0]} if len(geom) == 1 else {"type": "MultiPolygon", "coordinates": geom}}
        rest_feature = OsmFeature(o.index, feature, o.osm_id, feature["properties"], o.prefix, part_of=o.osm_id or o.name)
        o.parts.append(rest_feature)
        features.append(rest_feature)
        notes.append(f"{o.osm_id or o.name}: its building:parts leave {sum(a for _, a in pieces):.0f} m² of it uncovered, read as "
                     f"a part with the outline's own tags ('{name}')")
    return notes
