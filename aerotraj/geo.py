"""Geodesy: one local ENU frame per mission; WGS84 <-> ENU <-> Web Mercator / UTM via pyproj.

Nothing else in aerotraj does projections. ENU is the exact tangent-plane frame at the mission
origin (through ECEF), not a flat-earth approximation. A mission's frame comes from its input:
`LocalFrame.at_centroid` / `frame_for_geojson` put the origin at the mean of the input's points in
ECEF, which needs no special case next to the antimeridian or a pole (a mean of longitudes would).

Swapped coordinates (GeoJSON positions are [lon, lat]; a file written as [lat, lon] reads as another
place). What is caught, and how reliably:

* a "latitude" beyond +-90 whose "longitude" is a valid latitude: certain, named as swapped;
* one feature swapped among correct ones (or the other way round): it lies farther than
  MAX_AREA_RADIUS from the others and among them when swapped back; certain;
* a file read in a given mission frame (a plan's, a flight's origin) that lies far from it, and
  near it swapped: certain;
* a whole file swapped, both numbers within +-90: only from the shapes. Buildings are mostly
  right-angled, and read in the wrong order their corners are sheared by the two axes' different
  metres per degree (cos(lat) of one reading against the other's). `check_order` refuses a file
  whose corners are mostly right angles swapped and mostly not as given. It cannot tell where the
  two readings shear alike (near the equator with a longitude near 0), for footprints whose sides
  run north-south and east-west (right-angled both ways), or for shapes without right angles;
  those are not caught.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from aerotraj.errors import InputError, require

MAX_AREA_RADIUS = 10_000.0  # m: one mission's input lies within this of its centroid (the plane drops 8 m there)
SWAPPED = "they look like [lat, lon]; GeoJSON positions are [lon, lat]: swap the two numbers"
_RIGHT_TOL = 2.0  # degrees: a corner this close to 90 counts as a right angle
_STRAIGHT = 170.0  # degrees: a vertex this close to straight is no corner


_PER_THREAD = threading.local()


def _ecef_transformer():
    """WGS84 -> ECEF, one pyproj Transformer per thread: a Transformer is not safe to share
    across threads (the service's threads and the tests' would otherwise use one)."""
    t = getattr(_PER_THREAD, "to_ecef", None)
    if t is None:
        from pyproj import Transformer

        t = _PER_THREAD.to_ecef = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
    return t


@dataclass(frozen=True)
class LocalFrame:
    """East-north-up metres around (lat0, lon0, alt0) in WGS84 degrees / metres."""

    lat0: float
    lon0: float
    alt0: float = 0.0

    def __post_init__(self):
        require(-90 <= self.lat0 <= 90, "origin.lat", self.lat0, "latitude must be in [-90, 90] degrees")
        require(-180 <= self.lon0 <= 180, "origin.lon", self.lon0, "longitude must be in [-180, 180] degrees")

    @classmethod
    def at_centroid(cls, lon, lat, alt=None, field: str = "coordinates") -> LocalFrame:
        """The frame at the centroid of WGS84 points (degrees; `alt` metres, default 0): their mean
        in ECEF, brought back to the surface. The points must lie within MAX_AREA_RADIUS of it."""
        from pyproj import Transformer

        lon, lat = np.atleast_1d(np.asarray(lon, float)), np.atleast_1d(np.asarray(lat, float))
        alt = np.zeros_like(lat) if alt is None else np.broadcast_to(np.asarray(alt, float), lat.shape)
        require(lat.size > 0 and lon.shape == lat.shape, field, f"{lon.size} longitudes, {lat.size} latitudes", "needs at least one [lon, lat] point")
        for name, v, lim in (("lon", lon, 180), ("lat", lat, 90)):
            bad = ~np.isfinite(v) | (np.abs(v) > lim)
            require(not bad.any(), f"{field}.{name}", float(v[bad][0]) if bad.any() else None, f"must be finite WGS84 degrees in [-{lim}, {lim}]")
        require(np.isfinite(alt).all(), f"{field}.alt", float(alt[~np.isfinite(alt)][0]) if not np.isfinite(alt).all() else None, "must be finite metres")
        t = Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)
        mean = np.mean(np.column_stack(t.transform(lon, lat, np.zeros_like(lat))), axis=0)
        require(np.linalg.norm(mean) > 0.5 * 6.3e6, field, f"points spread over the globe ({lat.size} points)",
                f"must lie within {MAX_AREA_RADIUS:g} m of their centroid (one mission area)")
        lon0, lat0, _ = t.transform(*mean, direction="INVERSE")
        frame = cls(float(lat0), float(lon0), float(np.mean(alt)))
        enu = frame.to_enu(lat, lon, alt)
        far = int(np.argmax(np.hypot(enu[:, 0], enu[:, 1])))
        d = float(np.hypot(*enu[far, :2]))
        require(d <= MAX_AREA_RADIUS, field, f"[{lon[far]:g}, {lat[far]:g}] is {d / 1e3:.1f} km from the centroid ({lat0:.6f}, {lon0:.6f})",
                f"must lie within {MAX_AREA_RADIUS:g} m of their centroid (one mission area per file)")
        return frame

    def enu_near(self, lon, lat, field: str) -> np.ndarray:
        """(N, 2) ENU metres of [lon, lat] points at the frame's height, which must lie within
        MAX_AREA_RADIUS of the origin (the limit says when they would, swapped)."""
        lon, lat = np.asarray(lon, float), np.asarray(lat, float)
        xy = self.to_enu(lat, lon, np.full(lon.shape, self.alt0))[:, :2]
        d = float(np.hypot(xy[:, 0], xy[:, 1]).max())
        if d > MAX_AREA_RADIUS:
            limit = f"must lie within {MAX_AREA_RADIUS:g} m of the mission frame's origin"
            if np.all(np.abs(lon) <= 90):
                sw = self.to_enu(lon, lat, np.full(lon.shape, self.alt0))[:, :2]
                if np.hypot(sw[:, 0], sw[:, 1]).max() <= MAX_AREA_RADIUS:
                    limit += f"; swapped they would lie within it: {SWAPPED}"
            raise InputError(field, f"{d / 1e3:.1f} km from the mission origin ({self.lat0:.6f}, {self.lon0:.6f})", limit)
        return xy

    def to_dict(self) -> dict:
        """What run folders save (config.json) and `LocalFrame(**d)` reads back."""
        return {"lat0": self.lat0, "lon0": self.lon0, "alt0": self.alt0}

    @property
    def _to_ecef(self):
        return _ecef_transformer()

    @cached_property
    def _rot(self) -> np.ndarray:
        la, lo = math.radians(self.lat0), math.radians(self.lon0)
        # Rows: east, north, up expressed in ECEF.
        return np.array(
            [
                [-math.sin(lo), math.cos(lo), 0.0],
                [-math.sin(la) * math.cos(lo), -math.sin(la) * math.sin(lo), math.cos(la)],
                [math.cos(la) * math.cos(lo), math.cos(la) * math.sin(lo), math.sin(la)],
            ]
        )

    @cached_property
    def _origin_ecef(self) -> np.ndarray:
        return np.array(self._to_ecef.transform(self.lon0, self.lat0, self.alt0))

    def to_enu(self, lat, lon, alt) -> np.ndarray:
        """WGS84 degrees/metres -> (N, 3) ENU metres."""
        x, y, z = self._to_ecef.transform(np.asarray(lon, float), np.asarray(lat, float), np.asarray(alt, float))
        ecef = np.stack([np.atleast_1d(x), np.atleast_1d(y), np.atleast_1d(z)], axis=-1)
        return (ecef - self._origin_ecef) @ self._rot.T

    def to_wgs84(self, enu) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 3) ENU metres -> (lat, lon, alt) arrays."""
        enu = np.asarray(enu, float).reshape(-1, 3)
        ecef = enu @ self._rot + self._origin_ecef
        lon, lat, alt = self._to_ecef.transform(ecef[:, 0], ecef[:, 1], ecef[:, 2], direction="INVERSE")
        return np.asarray(lat), np.asarray(lon), np.asarray(alt)

    def to_mercator(self, lat, lon) -> np.ndarray:
        """WGS84 -> Web Mercator (EPSG:3857) metres, (N, 2). Mercator's scale is 1/cos(lat)."""
        from pyproj import Transformer

        t = Transformer.from_crs("EPSG:4326", "EPSG:3857", always_xy=True)
        x, y = t.transform(np.asarray(lon, float), np.asarray(lat, float))
        return np.stack([np.atleast_1d(x), np.atleast_1d(y)], axis=-1)

    @property
    def utm_epsg(self) -> int:
        """EPSG code of the WGS84 UTM zone holding the origin."""
        zone = int((self.lon0 + 180) // 6) + 1
        return (32600 if self.lat0 >= 0 else 32700) + zone

    def enu_to_crs(self, enu, epsg: int | None = None) -> np.ndarray:
        """ENU -> projected CRS coordinates (default: the origin's UTM zone), heights ellipsoidal."""
        from pyproj import Transformer

        lat, lon, alt = self.to_wgs84(enu)
        t = Transformer.from_crs("EPSG:4326", f"EPSG:{epsg or self.utm_epsg}", always_xy=True)
        x, y = t.transform(lon, lat)
        return np.stack([x, y, alt], axis=-1)


def position_problem(pos) -> str | None:
    """Why a GeoJSON position is not WGS84 [lon, lat] degrees (naming a swap when it looks like
    one), or None."""
    if len(pos) < 2 or not all(math.isfinite(v) for v in pos) or abs(pos[0]) > 180 or abs(pos[1]) > 90:
        limit = "must be [lon, lat] in WGS84 degrees: finite, lon in [-180, 180], lat in [-90, 90]"
        if len(pos) >= 2 and math.isfinite(pos[1]) and abs(pos[1]) > 90 and abs(pos[0]) <= 90:
            limit += f"; its latitude (2nd number) is not one but its 1st number is: {SWAPPED}"
        return limit
    return None


def frame_for_geojson(data, field: str = "geojson", ordered: bool = False) -> LocalFrame:
    """The mission frame of a GeoJSON object (FeatureCollection, Feature or geometry): at the
    centroid of its distinct positions (a ring's closing vertex counts once); the altitude is their
    mean third coordinate when every position has one, else 0 m. A bad position raises InputError
    naming where it is; so does a file that looks swapped (see the module's docstring), unless
    `ordered` (positions that came with named lat and lon, as in .osm XML)."""
    lon, lat, alt, paths, seen = [], [], [], [], set()
    found = list(_positions(data, field))
    for path, pos in found:
        problem = position_problem(pos)
        require(problem is None, path, list(pos), problem)
        if tuple(pos) in seen:
            continue
        seen.add(tuple(pos))
        lon.append(pos[0])
        lat.append(pos[1])
        alt.append(pos[2] if len(pos) > 2 else None)
        paths.append(path)
    if not lon:
        raise InputError(field, "no coordinates", "needs at least one geometry with [lon, lat] coordinates")
    if not ordered:
        _check_outliers(np.array(lon), np.array(lat), paths)
        check_order(_rings(found), field)
    return LocalFrame.at_centroid(lon, lat, None if None in alt else alt, field)


def _ground_distance(lon1, lat1, lon2, lat2) -> np.ndarray:
    """Great-circle metres on the mean Earth sphere (for telling places apart, not for surveying)."""
    p1, p2, dl = np.radians(lat1), np.radians(lat2), np.radians(np.asarray(lon2) - np.asarray(lon1))
    a = np.sin((p2 - p1) / 2) ** 2 + np.cos(p1) * np.cos(p2) * np.sin(dl / 2) ** 2
    return 2 * 6_371_008.8 * np.arcsin(np.sqrt(np.clip(a, 0, 1)))


def _check_outliers(lon: np.ndarray, lat: np.ndarray, paths: list[str]) -> None:
    """A position far from the file's first one that lies near it with its two numbers swapped:
    one of the two is in the other order."""
    far = _ground_distance(lon, lat, lon[0], lat[0]) > MAX_AREA_RADIUS
    back = (np.abs(lon) <= 90) & (_ground_distance(lat, lon, lon[0], lat[0]) <= MAX_AREA_RADIUS)
    for k in np.flatnonzero(far & back)[:1]:
        d = float(_ground_distance(lon[k], lat[k], lon[0], lat[0]))
        raise InputError(paths[k], [float(lon[k]), float(lat[k])],
                         f"lies {d / 1e3:.0f} km from {paths[0]} and next to it with its two numbers swapped: "
                         f"one of the two is in the other order; {SWAPPED}")


def _rings(found) -> list[np.ndarray]:
    """The closed rings among `_positions`' output (polygons' rings, closed lines), as (N, 2)."""
    groups: dict[str, list] = {}
    for path, pos in found:
        if path.endswith("]"):
            groups.setdefault(path.rsplit("[", 1)[0], []).append(pos[:2])
    return [np.array(g, float) for g in groups.values() if len(g) >= 4 and g[0] == g[-1]]


def _corner_angles(lonlat: np.ndarray) -> np.ndarray:
    """Degrees at each vertex of a ring of (lon, lat) in a local equirectangular plane."""
    ring = lonlat[:-1] if np.array_equal(lonlat[0], lonlat[-1]) else lonlat
    ring = ring[np.any(ring != np.roll(ring, -1, axis=0), axis=1)]
    xy = (ring - ring.mean(axis=0)) * [math.cos(math.radians(float(ring[:, 1].mean()))), 1.0]
    a, b = np.roll(xy, 1, axis=0) - xy, np.roll(xy, -1, axis=0) - xy
    cos = np.sum(a * b, axis=1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
    return np.degrees(np.arccos(np.clip(cos, -1, 1)))


def check_order(rings: list[np.ndarray], field: str) -> None:
    """Refuse rings ((N, 2) [lon, lat] each) whose corners are mostly right angles read as [lat, lon]
    and mostly not as given: a file of buildings written in the wrong order (module docstring)."""
    if not rings or any(np.abs(r[:, 0]).max() > 90 for r in rings):
        return  # a first number beyond +-90 is no latitude: the order is right
    given, swapped = [], []
    for r in rings:
        a, b = _corner_angles(r), _corner_angles(r[:, ::-1])
        corner = a < _STRAIGHT
        given.append(np.abs(a[corner] - 90) < _RIGHT_TOL)
        swapped.append(np.abs(b[corner] - 90) < _RIGHT_TOL)
    given, swapped = np.concatenate(given), np.concatenate(swapped)
    n = len(given)
    if n >= 4 and swapped.sum() >= 0.75 * n and given.sum() <= 0.25 * n:
        raise InputError(field, f"{n} corners: {int(given.sum())} right angles as [lon, lat], {int(swapped.sum())} as [lat, lon]",
                         f"buildings are mostly right-angled: {SWAPPED}")


def _positions(obj, path: str):
    """(path, position) of every GeoJSON position under `obj`; what is not GeoJSON is left to the
    reader of that object to report."""
    if isinstance(obj, dict):
        if obj.get("type") == "FeatureCollection" and isinstance(obj.get("features"), list):
            for k, f in enumerate(obj["features"]):
                yield from _positions(f, f"features[{k}]" if path == "geojson" else f"{path}.features[{k}]")
        elif obj.get("type") == "Feature":
            yield from _positions(obj.get("geometry"), f"{path}.geometry" if path != "geojson" else "feature.geometry")
        elif obj.get("type") == "GeometryCollection" and isinstance(obj.get("geometries"), list):
            for k, g in enumerate(obj["geometries"]):
                yield from _positions(g, f"{path}.geometries[{k}]")
        elif "coordinates" in obj:
            yield from _coordinates(obj["coordinates"], f"{path}.coordinates")


def _coordinates(c, path: str):
    if isinstance(c, (list, tuple)):
        if c and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in c):
            yield path, [float(v) for v in c]
        else:
            for k, v in enumerate(c):
                yield from _coordinates(v, f"{path}[{k}]")


# Default mission origin for simulated worlds: a campus lawn in Los Angeles (USC, the paper's home).
DEFAULT_ORIGIN = LocalFrame(34.0205, -118.2856, 60.0)
