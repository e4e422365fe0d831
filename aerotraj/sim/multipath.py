"""GNSS beside tall walls: the sky a facade hides and the facade's reflections, from the scene's
geometry (off by default; aerotraj.sim.sensors adds it to the open-sky error model).

Per fix, at the antenna's true position, against the scene's buildings (ray cast by Embree):

* Satellites: `satellites` directions, fixed over a flight (a 15-minute flight moves them a few
  degrees), azimuth uniform and sin(elevation) uniform above the `mask_deg` elevation mask
  (uniform over the visible sky), drawn per flight.
* Blocked: a satellite whose line of sight meets a building loses its direct signal.
* Reflected: the nearest facade (the closest building point, where that surface is a wall) is a
  mirror. A satellite on the antenna's side of the facade's plane whose mirror image is seen
  through the facade (the ray towards the image meets the facade there) also arrives by the wall,
  delayed by delta = 2 d (s . n) (d: distance to the facade's plane, s: the satellite's unit
  direction, n: the facade's normal), where the satellite is in view of that point of the wall. With its direct signal, the code multipath error is
  alpha delta' cos(phi) / (1 + alpha cos(phi)) (delta' = min(delta, D/2 chip), the flat part of a
  narrow correlator's error envelope, D = `correlator_chips`; alpha = `reflection_amplitude`;
  phi = 2 pi delta / lambda_L1 plus a phase of its own); without it (NLOS) the error is the whole
  delay delta, the tracked signal being the reflection (Kaplan and Hegarty, "Understanding GPS/GNSS",
  3rd ed. 2017; Groves, "Principles of GNSS, Inertial, and Multisensor Integrated Navigation
  Systems", 2nd ed. 2013, on multipath and non-line-of-sight reception). Each satellite's error
  is low-passed by the receiver's carrier smoothing (`smoothing_s`).
* The fix: the least-squares position (and clock) error of those range errors over the
  satellites in use (a direct or NLOS signal); with fewer than 4 in use, no fix. The open-sky error
  (bias and noise of aerotraj.sim.sensors) scales per axis with the dilution of precision of the
  satellites in use over that of the whole sky, and so does the receiver's reported 1-sigma.

So the fix degrades where walls are high and near: the hidden sky grows with the facade's height
over the antenna and its nearness, the reflections' delay with the distance (up to the envelope's
cap). Hand-written: a few NumPy lines per step; Open3D casts the rays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, Field

from aerotraj.world.mesh import BUILDING_LABELS, SceneMesh

CHIP = 299_792_458.0 / 1.023e6  # m, one GPS C/A code chip
L1 = 299_792_458.0 / 1575.42e6  # m, the L1 carrier's wavelength


class MultipathConfig(BaseModel):
    enabled: bool = Field(False, description="the fix degrades beside walls (off: the open-sky model alone)")
    satellites: int = Field(20, ge=4, le=60, description="in view above the mask under open sky (GPS + Galileo)")
    mask_deg: float = Field(10.0, ge=0, lt=90, description="deg, the receiver's elevation mask")
    reflection_amplitude: float = Field(0.32, ge=0, lt=1, description="a facade's reflection relative to the direct signal "
                                                                         "(10 dB: an RHCP antenna rejecting the mostly LHCP reflection)")
    correlator_chips: float = Field(0.1, gt=0, le=1, description="early-late spacing of the code correlator (narrow: 0.1)")
    smoothing_s: float = Field(20.0, gt=0, description="s, the receiver's carrier smoothing of the code")


@dataclass(frozen=True)
class Sky:
    """Per fix: the multipath position error (ENU m), the DOP ratio per axis (in use / open sky),
    whether there was a fix (>= 4 satellites in use) and how many were in use."""

    error: np.ndarray  # (N, 3)
    dop_ratio: np.ndarray  # (N, 3)
    fix: np.ndarray  # (N,) bool
    in_use: np.ndarray  # (N,) int


def constellation(cfg: MultipathConfig, rng: np.random.Generator) -> np.ndarray:
    """(satellites, 3) ENU unit directions uniform over the sky above the mask."""
    az = rng.uniform(0.0, 2 * math.pi, cfg.satellites)
    sin_el = rng.uniform(math.sin(math.radians(cfg.mask_deg)), 1.0, cfg.satellites)
    cos_el = np.sqrt(1 - sin_el**2)
    return np.column_stack([cos_el * np.sin(az), cos_el * np.cos(az), sin_el])


def _dop(used: np.ndarray, sats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per fix the (4, 4) covariance factor (H^T H)^-1 of the satellites in use (pseudo-inverse
    where fewer than 4), and H (satellites, 4): rows [-s, 1]."""
    H = np.column_stack([-sats, np.ones(len(sats))])
    A = np.einsum("ns,si,sj->nij", used.astype(float), H, H)
    return np.linalg.pinv(A), H


class Buildings:
    """The scene's building surfaces for GNSS ray casting (Open3D RaycastingScene)."""

    def __init__(self, mesh: SceneMesh):
        import open3d as o3d

        sub = mesh.select(list(BUILDING_LABELS))
        self._scene = o3d.t.geometry.RaycastingScene()
        if len(sub.triangles):
            self._scene.add_triangles(o3d.core.Tensor(sub.vertices.astype(np.float32)), o3d.core.Tensor(sub.triangles.astype(np.uint32)))
        self.empty = not len(sub.triangles)

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Distance along each ray to the first building surface (inf: none)."""
        import open3d as o3d

        rays = np.hstack([origins, directions]).astype(np.float32)
        return self._scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()

    def nearest_wall(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per point the distance to the nearest building surface's plane and its outward horizontal
        normal; NaN normal where that surface is not a wall (a roof, or no building)."""
        import open3d as o3d

        out = self._scene.compute_closest_points(o3d.core.Tensor(points.astype(np.float32)))
        closest, normal = out["points"].numpy().astype(float), out["primitive_normals"].numpy().astype(float)
        wall = np.abs(normal[:, 2]) < 0.3
        n = normal * [1.0, 1.0, 0.0]
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
        n = np.where(np.sum((points - closest) * n, axis=1, keepdims=True) < 0, -n, n)  # towards the antenna
        d = np.abs(np.sum((points - closest) * n, axis=1))
        n[~wall] = np.nan
        return d, n


def sky_errors(cfg: MultipathConfig, mesh: SceneMesh, positions: np.ndarray, rate_hz: float, rng: np.random.Generator) -> Sky:
    """The module docstring's model at the antenna's `positions` (N, 3), fixes at `rate_hz`."""
    from aerotraj.sim.kinematics import low_pass

    positions = np.asarray(positions, float)
    N, sats = len(positions), constellation(cfg, rng)
    S = len(sats)
    phase = rng.uniform(0.0, 2 * math.pi, S)
    geo = Buildings(mesh)
    if geo.empty or not N:
        return Sky(np.zeros((N, 3)), np.ones((N, 3)), np.ones(N, bool), np.full(N, S))
    origins, towards = np.repeat(positions, S, axis=0), np.tile(sats, (N, 1))
    direct = ~np.isfinite(geo.cast(origins, towards)).reshape(N, S)
    d, n = geo.nearest_wall(positions)
    sn = np.einsum("sj,nj->ns", sats, np.nan_to_num(n))  # s . n per fix and satellite
    image = sats[None] - 2 * sn[..., None] * np.nan_to_num(n)[:, None, :]  # towards the mirror image, into the facade
    t = geo.cast(origins, image.reshape(-1, 3)).reshape(N, S)
    expected = d[:, None] / np.maximum(sn, 1e-6)
    on_facade = np.isfinite(n[:, :1]) & (sn > 0.02) & (np.abs(t - expected) < 0.05 * expected + 0.2)
    bounce = origins + image.reshape(-1, 3) * np.where(on_facade, t, 0.0).reshape(-1, 1) + towards * 0.05
    reflected = on_facade & ~np.isfinite(geo.cast(bounce, towards)).reshape(N, S)  # the wall sees the satellite
    delay = np.where(reflected, 2 * d[:, None] * sn, 0.0)
    alpha = cfg.reflection_amplitude
    c = np.cos(2 * math.pi * delay / L1 + phase)
    capped = np.minimum(delay, cfg.correlator_chips / 2 * CHIP)
    rng_err = np.where(direct, alpha * capped * c / (1 + alpha * c), delay)  # multipath, or NLOS
    used = direct | reflected
    rng_err = low_pass(np.where(used, rng_err, 0.0), 1.0 / rate_hz, cfg.smoothing_s)
    Q, H = _dop(used, sats)
    error = np.einsum("nij,sj,ns->ni", Q, H, np.where(used, rng_err, 0.0))[:, :3]
    Q0, _ = _dop(np.ones((1, S), bool), sats)
    ratio = np.sqrt(np.clip(np.diagonal(Q, axis1=1, axis2=2)[:, :3], 0, None) / np.diagonal(Q0[0])[:3])
    fix = used.sum(axis=1) >= 4
    return Sky(np.where(fix[:, None], error, 0.0), np.where(fix[:, None], ratio, 1.0), fix, used.sum(axis=1))
