"""`Lod2`: a building's LOD2 solid, and distances between points and planar surfaces.

The solid is what `aerotraj.world.building` builds a `Building` from, with its roof planes free:
walls standing on `base` along the footprint, the roof the lower envelope of planes
z = a*x + b*y + c over the footprint (`solid_faces`), the ground surface closing it at `base`;
a pitched roof on a non-convex footprint or with courtyards is its straight-skeleton faces
instead (`free`, as the building's), which the fit leaves as they are.
A recon building gives the first one (`from_building`: its own roof shape's planes; a building of
several parts one per part, `lod2_models`, of which `exposed_faces` are the building's surface);
`aerotraj.model.lod2_fit` moves its walls, roof planes and base onto a collected model. Any set of
planes gives a closed solid, so a fit never opens it.

Distances to surfaces use Open3D's closest-point query on the faces' triangulation
(`aerotraj.world.mesh.faces_to_mesh`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from functools import cached_property

import numpy as np

from aerotraj.errors import require
from aerotraj.world.building import Building
from aerotraj.world.mesh import ROOF, WALL, SceneMesh, faces_to_mesh
from aerotraj.world.solid import Face, bottom_face, solid_faces


@dataclass(frozen=True, eq=False)
class Lod2:
    """A building's LOD2 solid in ENU metres; `figures`: how it was made (JSON scalars, written
    beside it as attributes)."""

    name: str
    footprint: np.ndarray  # (M,2) CCW, no repeated closing vertex
    holes: tuple  # (H,2) rings, CW (one-plane roofs only)
    base: float  # ground height: the walls' foot and the ground surface
    planes: np.ndarray  # (P,3) roof planes; P > 1 needs a convex footprint without holes
    roof_shape: str  # the OSM roof:shape the planes stand for
    figures: dict = field(default_factory=dict)
    parent: str | None = None  # a building part's: the name of the building it is part of; None: a building
    free: tuple | None = None  # the roof's faces (world.skeleton.RoofFace) where they are not the planes' lower envelope (a pitched roof on an L, T, U footprint or a courtyard)

    def __post_init__(self):
        object.__setattr__(self, "planes", np.asarray(self.planes, float).reshape(-1, 3))
        require(len(self.planes) >= 1, "planes", self.planes.tolist(), "needs at least one roof plane")
        require(len(self.planes) == 1 or not self.holes or self.free is not None, "holes", len(self.holes),
                "only a one-plane roof or a skeleton roof (free) may have courtyards")

    @cached_property
    def _faces(self) -> tuple[list[Face], list[Face]]:
        return solid_faces(self.footprint, self.holes, self.base, self.planes, None if self.free is None else list(self.free))

    def wall_faces(self) -> list[Face]:
        return list(self._faces[0])

    def roof_faces(self) -> list[Face]:
        return list(self._faces[1])

    def ground_face(self) -> Face:
        return bottom_face(self.footprint, self.holes, self.base)

    def faces(self) -> list[Face]:
        """Walls, roof faces, then the ground face: the closed surface."""
        return self.wall_faces() + self.roof_faces() + [self.ground_face()]

    @cached_property
    def polygon(self):
        from shapely.geometry import Polygon

        return Polygon(self.footprint, self.holes)

    @property
    def top(self) -> float:
        """Absolute z of the highest roof point."""
        return float(max(f.polygon[:, 2].max() for f in self.roof_faces()))

    @property
    def eave(self) -> float:
        """Absolute z of the lowest roof edge along the walls."""
        return float(min(w.polygon[2:, 2].min() for w in self.wall_faces()))

    def mesh(self) -> SceneMesh:
        """Watertight triangle mesh, labels WALL / ROOF (the ground face is labelled WALL)."""
        faces = self.faces()
        return faces_to_mesh(faces, [ROOF if f.kind == "roof" else WALL for f in faces])

    @cached_property
    def volume(self) -> float:
        """m³ enclosed (signed tetrahedra of the closed mesh)."""
        m = self.mesh()
        v = m.vertices[m.triangles]
        return float(np.einsum("ij,ij->i", v[:, 0], np.cross(v[:, 1], v[:, 2])).sum() / 6.0)

    @property
    def lod1_top(self) -> float:
        """z of the LOD1 block's flat top: the footprint's prism of the same volume."""
        return self.base + self.volume / self.polygon.area


def from_building(b: Building, figures: dict | None = None) -> Lod2:
    """The LOD2 solid of a `Building` (the same faces as `Building.faces()` and its bottom)."""
    require(b.parts == (b,), "building", b.name, "a building of several parts has no one LOD2 solid: one per part (lod2_models)")
    free = None if b.free_faces is None else tuple(b.free_faces)
    return Lod2(b.name, b.footprint, b.holes, b.base, b.planes, b.roof_shape, dict(figures or {}), free=free)


def lod2_models(b, figures: dict | None = None) -> list[Lod2]:
    """The LOD2 solids of a building: its own; of a building of several parts one per part, named
    "<building>/<part>", with the building's name as `parent`."""
    if b.parts == (b,):
        return [from_building(b, figures)]
    return [replace(from_building(p, figures), name=f"{b.name}/{p.name}", parent=b.name) for p in b.parts]


def exposed_faces(models: list[Lod2]) -> list[list[Face]]:
    """Each part's faces (walls, roof faces, ground) less what the other parts cover
    (`aerotraj.world.parts.exposed`): a building of one part's are all its faces."""
    from aerotraj.world.parts import exposed

    parts = tuple(models)
    return [[g for f in m.faces() for g in exposed(f, i, parts)] for i, m in enumerate(parts)]


def surface_distances(points: np.ndarray, faces: list[Face]) -> np.ndarray:
    """(N,) distance (m) from each point to the nearest of `faces`."""
    import open3d as o3d

    pts = np.asarray(points, float).reshape(-1, 3)
    if not len(pts):
        return np.zeros(0)
    m = faces_to_mesh(faces, [0] * len(faces))
    # Local coordinates: Open3D's query is in float32.
    o = m.vertices.mean(axis=0)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor((m.vertices - o).astype(np.float32)), o3d.core.Tensor(m.triangles.astype(np.uint32)))
    return scene.compute_distance(o3d.core.Tensor((pts - o).astype(np.float32))).numpy().astype(float)


def moved_faces(faces: list[Face], T: np.ndarray) -> list[Face]:
    """`faces` moved by the rigid transform T (4x4)."""
    R, t = np.asarray(T, float)[:3, :3], np.asarray(T, float)[:3, 3]
    return [Face(f.polygon @ R.T + t, R @ f.normal, f.kind, tuple(h @ R.T + t for h in f.holes)) for f in faces]


def sample_faces(faces: list[Face], spacing: float) -> np.ndarray:
    """(N,3) samples on a `spacing` grid in each face's plane."""
    from aerotraj.world.scene import _sample_face

    require(spacing > 0, "spacing", spacing, "must be > 0 m")
    return np.vstack([_sample_face(f.polygon, f.holes, f.normal, spacing) for f in faces] or [np.zeros((0, 3))])


def rms(d: np.ndarray) -> float | None:
    return round(float(np.sqrt(np.mean(np.square(d)))), 4) if len(d) else None
