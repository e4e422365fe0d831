"""How a spinning LiDAR sees glass (a curtain wall's panes, label GLASS): most beams come back
from somewhere else, or not at all.

Glass is specular: its reflection (Fresnel, 4 % per face of clear float glass at normal incidence,
n = 1.52; more in the near infrared for the coated solar-control panes of a curtain wall) comes
back to the receiver only when a beam meets the pane close to its normal; otherwise it leaves in
the mirror direction, and what the pane transmits goes on into the building. Scans of glass show
the three outcomes: the pane itself, seen only within a narrow cone of angles about its normal
(Foster, Sun, Park and Kuipers, "VisAGGE: Visible angle grid for glass environments", ICRA 2013);
what stands behind it; and mirrored points, placed along the beam at the length of the path via
the pane, i.e. behind the facade (Zhao, Yang and Schwertfeger, "Mapping with reflection: detection
and utilization of reflection in 3D lidar scans", SSRR 2020; Li, Zhao and Schwertfeger, Sensors 2024).

Per beam that hits glass at incidence angle theta, one uniform draw picks:

1. a return from the pane, probability p(theta) = pane * exp(-theta² / (2 lobe²)) + dust (the
   specular lobe; the faint diffuse share of a facade's film of dust);
2. else a return from behind the pane (the floor slabs, the core), probability transmittance²
   (through the pane and back), at the range of the whole path;
3. else a mirror ghost, probability reflectance² (via the pane there and back): the return of
   what the mirrored beam hit, reported along the original beam at the path's length;
4. else none.

The defaults are of coated solar-control double glazing at 865-905 nm (near-infrared
transmittance and reflectance each 0.2-0.5 in glazing makers' EN 410 spectral data), the lobe
a few degrees wide (the flatness of a pane set in a frame, bowed by the gas in its cavity).
Returns of 2. and 3. carry the intensity of what they hit times the two-way factor. The second
leg is cast by Embree through the scene without its glass; a second pane on that leg is not
modelled (the slabs and the core stop nearly every beam first).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from pydantic import BaseModel, Field

from aerotraj.world.mesh import GLASS, SceneMesh


class GlassConfig(BaseModel):
    pane: float = Field(1.0, ge=0, le=1, description="return probability from the pane at normal incidence")
    lobe_deg: float = Field(5.0, gt=0, le=45, description="deg, 1-sigma width of the pane's specular lobe")
    dust: float = Field(0.02, ge=0, le=1, description="return probability from the pane at any angle (dust, dirt)")
    transmittance: float = Field(0.35, ge=0, le=1, description="one pass through the pane, near infrared")
    reflectance: float = Field(0.35, ge=0, le=1, description="one mirror reflection off the pane, near infrared")

    def model_post_init(self, _context) -> None:
        from aerotraj.errors import require

        total = self.transmittance + self.reflectance
        require(total <= 1, "glass.transmittance + glass.reflectance", round(total, 6), "must be <= 1 (energy)")


class GlassOptics:
    """The glass model of the module docstring for one scene: resolves the raw hits on its panes."""

    def __init__(self, mesh: SceneMesh, cfg: GlassConfig, nthreads: int = 1):
        import open3d as o3d

        self.mesh, self.cfg, self.nthreads = mesh, cfg, int(nthreads)
        keep = np.flatnonzero(mesh.labels != GLASS)
        self._ids = keep.astype(np.uint32)  # triangle ids of the scene without glass, in the whole mesh's numbering
        self._scene = o3d.t.geometry.RaycastingScene()
        self._scene.add_triangles(o3d.core.Tensor(mesh.vertices.astype(np.float32)),
                                  o3d.core.Tensor(mesh.triangles[keep].astype(np.uint32)))

    def pane_probability(self, cos_incidence: np.ndarray) -> np.ndarray:
        theta = np.degrees(np.arccos(np.clip(np.abs(cos_incidence), 0.0, 1.0)))
        return np.minimum(1.0, self.cfg.pane * np.exp(-0.5 * (theta / self.cfg.lobe_deg) ** 2) + self.cfg.dust)

    def resolve(self, hits, rng: np.random.Generator):
        """`hits` (aerotraj.sim.raycast.Hits, with origins) with every glass hit replaced by its
        outcome: range of the whole path, triangle, normal and leg direction of what returned, and
        the two-way gain; no hit (inf) where nothing came back. Draws only for glass hits."""
        import open3d as o3d

        finite = np.isfinite(hits.t_hit)
        on = np.flatnonzero(finite & (self.mesh.labels[np.where(finite, hits.triangle, 0)] == GLASS))
        gain = np.ones(len(hits.t_hit), np.float32)
        if not len(on):
            return replace(hits, gain=gain)
        t, tri, normal, direction = hits.t_hit.copy(), hits.triangle.copy(), hits.normal.copy(), hits.direction.copy()
        d, n = direction[on], normal[on]
        cos = np.einsum("ij,ij->i", d, n)
        p = self.pane_probability(cos)
        u = rng.random(len(on))
        T2, R2 = self.cfg.transmittance**2, self.cfg.reflectance**2
        through = (u >= p) & (u < p + (1 - p) * T2)
        ghost = (u >= p + (1 - p) * T2) & (u < p + (1 - p) * (T2 + R2))
        t[on[~(through | ghost) & (u >= p)]] = np.inf  # neither the pane nor a second leg came back
        legs = np.flatnonzero(through | ghost)
        if len(legs):
            k = on[legs]
            leg_dir = d[legs] - np.where(ghost[legs], 2 * cos[legs], 0.0)[:, None] * n[legs]  # the mirror direction for ghosts
            start = hits.origin[k] + d[legs] * t[k, None] + leg_dir * 1e-3
            out = self._scene.cast_rays(o3d.core.Tensor(np.hstack([start, leg_dir]).astype(np.float32)), nthreads=self.nthreads)
            t2 = out["t_hit"].numpy()
            hit = np.isfinite(t2)
            t[k] = np.where(hit, t[k] + 1e-3 + t2, np.inf)
            tri[k[hit]] = self._ids[out["primitive_ids"].numpy()[hit]]
            normal[k[hit]] = out["primitive_normals"].numpy()[hit]
            direction[k[hit]] = leg_dir[hit]
            gain[k] = np.where(ghost[legs], R2, T2)
        return replace(hits, t_hit=t, triangle=tri, normal=normal, direction=direction, gain=gain)
