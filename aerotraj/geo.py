"""Geodesy: one local ENU frame per mission; WGS84 <-> ENU <-> Web Mercator / UTM via pyproj.

Nothing else in aerotraj does projections. ENU is the exact tangent-plane frame at the mission
origin (through ECEF), not a flat-earth approximation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from aerotraj.errors import require


@dataclass(frozen=True)
class LocalFrame:
    """East-north-up metres around (lat0, lon0, alt0) in WGS84 degrees / metres."""

    lat0: float
    lon0: float
    alt0: float = 0.0

    def __post_init__(self):
        require(-90 <= self.lat0 <= 90, "origin.lat", self.lat0, "latitude must be in [-90, 90] degrees")
        require(-180 <= self.lon0 <= 180, "origin.lon", self.lon0, "longitude must be in [-180, 180] degrees")

    @cached_property
    def _to_ecef(self):
        from pyproj import Transformer

        return Transformer.from_crs("EPSG:4979", "EPSG:4978", always_xy=True)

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


# Default mission origin for simulated worlds: a campus lawn in Los Angeles (USC, the paper's home).
DEFAULT_ORIGIN = LocalFrame(34.0205, -118.2856, 60.0)
