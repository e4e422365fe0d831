"""Unfolding and meshing (paper, "Optimized Trajectory Generation": unfolding, meshing).

Each planar face of a `Building` becomes a `Chart`: the face laid flat in its own plane with axes
(u, v, n). u is the direction of the scan lines on that face for the sub-tour's fixed LiDAR spin
axis s (u = s x n: the scan plane, perpendicular to s, cuts the face along u), so legs flown along u
are in the *parallel* orientation. For the sides (s vertical) u is horizontal along each wall and
the walls, ordered around the footprint, form one strip (perimeter position x height; gable walls
keep their triangular tops). Roof faces (s horizontal, perpendicular to the roof's dominant
direction) are each laid flat in their own plane; a flat roof, convex or not, is one chart whose
polygon is the roof itself (with courtyard holes). Roof faces steeper than 45 degrees (mansard and
gambrel lower slopes) are scanned with the walls: with the roof's horizontal spin axis their
normal would lie nearly along the spin axis and no distance near 20 m would reach the density.

Meshing puts a grid of (scan length / 2) x (scan width / 2) cells on each chart, long side along u,
centred on the chart's bounding box, and keeps every cell that overlaps the face: the union of
kept cells covers the face, including the non-convex parts (the paper meshes the convex hull of
a non-convex roof instead; meshing the polygon itself covers the same surface with fewer cells).
The scan width and length of a face come from the analytic density model evaluated for the actual
geometry (`footprint_on_face`): for walls and flat roofs this is exactly `scan_footprint`; for a
pitched face, whose normal is not in the scan plane, the drone stands off along the normal's
projection on the scan plane and the footprint is measured on the tilted face.

Uses shapely for polygon overlap tests; the rest is NumPy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from aerotraj.errors import InputError
from aerotraj.lidar import LidarSpec

_Z = np.array([0.0, 0.0, 1.0])


@dataclass
class Chart:
    """One face laid flat: 3D point o, unit axes u (scan lines), v, n (outward normal)."""

    index: int
    kind: str  # "wall" or "roof"
    o: np.ndarray
    u: np.ndarray
    v: np.ndarray
    n: np.ndarray
    polygon: np.ndarray  # (K,2) face outline in (u, v) metres
    holes: tuple = ()
    layout: np.ndarray = field(default_factory=lambda: np.zeros(2))  # offset in the unfolded picture
    layout_axes: np.ndarray = field(default_factory=lambda: np.eye(2))  # (u, v) -> picture rotation

    def to_3d(self, uv) -> np.ndarray:
        uv = np.atleast_2d(np.asarray(uv, float))
        return self.o + uv[:, :1] * self.u + uv[:, 1:2] * self.v

    def to_picture(self, uv) -> np.ndarray:
        return np.atleast_2d(np.asarray(uv, float)) @ self.layout_axes.T + self.layout

    def shapely(self):
        import shapely

        return shapely.Polygon(self.polygon, [h for h in self.holes])


def _chart(index: int, face, spin_axis: np.ndarray) -> Chart:
    n = np.asarray(face.normal, float)
    u = np.cross(spin_axis, n)
    if np.linalg.norm(u) < 1e-6:  # face perpendicular to the spin axis: any in-plane direction
        u = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    o = np.asarray(face.polygon, float)[0]
    flat = lambda ring: (np.asarray(ring, float) - o) @ np.stack([u, v]).T  # noqa: E731
    return Chart(index, face.kind, o, u, v, n, flat(face.polygon), tuple(flat(h) for h in getattr(face, "holes", ())))


STEEP = np.radians(45.0)  # roof faces steeper than this are scanned with the walls (spin axis vertical)


def split_faces(building) -> tuple[list, list]:
    """(faces for the sides tour, faces for the roof tour): walls and steep roof faces vs the rest."""
    steep = [f for f in building.roof_faces() if abs(f.normal[2]) < np.cos(STEEP)]
    return building.wall_faces() + steep, [f for f in building.roof_faces() if abs(f.normal[2]) >= np.cos(STEEP)]


def unfold_sides(building, faces=None) -> list[Chart]:
    """Walls as one strip: picture x = position along the footprint ring, picture y = height."""
    import shapely

    faces = split_faces(building)[0] if faces is None else faces
    rings = [shapely.LinearRing(building.footprint)] + [shapely.LinearRing(h) for h in building.holes]
    offsets = np.cumsum([0.0] + [r.length + 10.0 for r in rings])  # courtyard strips after the outer one
    charts = []
    for k, face in enumerate(faces):
        c = _chart(k, face, _Z)
        start = c.to_3d([[c.polygon[:, 0].min(), 0.0]])[0]
        dist = [r.distance(shapely.Point(start[:2])) for r in rings]
        j = int(np.argmin(dist))
        s = rings[j].project(shapely.Point(start[:2]))
        if s > rings[j].length - 1e-6:
            s = 0.0
        c.layout = np.array([offsets[j] + s - c.polygon[:, 0].min(), c.o[2] - building.base])
        charts.append(c)
    return charts


def roof_dominant_direction(building) -> np.ndarray:
    """Horizontal unit vector: the ridge for pitched roofs, else the min. rotated rectangle's long side."""
    a = float(building.ridge)
    return np.array([np.cos(a), np.sin(a), 0.0])


def roof_spin_axis(building) -> np.ndarray:
    """Roof tour's spin axis: horizontal, perpendicular to the dominant direction (scan plane along it)."""
    d = roof_dominant_direction(building)
    return np.array([-d[1], d[0], 0.0])


def unfold_roof(building, spin_axis: np.ndarray, faces=None) -> list[Chart]:
    """Each roof face laid flat in its own plane, placed at its position seen from above."""
    faces = split_faces(building)[1] if faces is None else faces
    charts = []
    for k, face in enumerate(faces):
        c = _chart(k, face, spin_axis)
        uh = c.u[:2] / max(np.linalg.norm(c.u[:2]), 1e-9)
        c.layout_axes = np.array([[uh[0], -uh[1]], [uh[1], uh[0]]])
        c.layout = c.o[:2]
        charts.append(c)
    return charts


# ------------------------------------------------------------------------------- density on a face

def surface_density(spec: LidarSpec, sensor, rotation, points, normals) -> np.ndarray:
    """Points/m² that one frame from `sensor` (world <- sensor `rotation`) puts at `points`.

    The general form of lidar.py's model: density = (1 - dropout) cos(incidence) / (r² cos(e) da de)
    for a ray at elevation e from the scan plane (it reduces to cos³a cos²e / (h² da de) on a plane
    containing the spin axis). Zero outside the beams, outside the range, or on back faces.
    Occlusion is not modelled (the simulator does that).
    """
    # Per axis, not as one (..., 3) array: NumPy's reductions over a last axis of 3 are slow, and the
    # planner calls this on (waypoints, samples) grids. The elevation only where the rest lets a return in.
    p, s, nrm = np.asarray(points, float), np.asarray(sensor, float), np.asarray(normals, float)
    d = [p[..., k] - s[..., k] for k in range(3)]
    r = np.maximum(np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2]), 1e-9)
    cos_inc = -(d[0] * nrm[..., 0] + d[1] * nrm[..., 1] + d[2] * nrm[..., 2]) / r
    inside = (r <= spec.max_range) & (r >= spec.min_range) & (cos_inc > 0)
    z, ri = np.asarray(rotation, float)[:, 2], r[inside]
    e = np.arcsin(np.clip((d[0][inside] * z[0] + d[1][inside] * z[1] + d[2][inside] * z[2]) / ri, -1, 1))
    elev = spec.beam_elevations()
    rho = (1 - spec.dropout) * cos_inc[inside] / (ri**2 * np.cos(e) * spec.azimuth_spacing * spec.beam_spacing)
    out = np.zeros(inside.shape)
    out[inside] = np.where((e >= elev[0] - 1e-12) & (e <= elev[-1] + 1e-12), rho, 0.0)
    return out


def mount_rotation(spin_axis) -> np.ndarray:
    """A world <- sensor rotation with z = spin axis (azimuth does not change the density model)."""
    z = np.asarray(spin_axis, float) / np.linalg.norm(spin_axis)
    x = np.cross(z, [1.0, 0, 0] if abs(z[0]) < 0.9 else [0, 1.0, 0])
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def standoff(chart: Chart, spin_axis, distance: float) -> np.ndarray:
    """Offset from a surface point to its waypoint: along the normal's part in the scan plane,
    long enough that the perpendicular distance to the face is `distance`."""
    s = np.asarray(spin_axis, float)
    w = chart.n - (chart.n @ s) * s
    w /= np.linalg.norm(w)
    return w * distance / float(chart.n @ w)


@dataclass(frozen=True)
class FaceFootprint:
    length: float  # along u (scan lines): the scan length
    width: float  # along v: the scan width
    peak: float  # density at the foot of the stand-off


def footprint_on_face(spec: LidarSpec, chart: Chart, spin_axis, distance: float, density: float) -> FaceFootprint:
    """Extent along u and v, through the stand-off's foot, where one frame reaches `density`."""
    off = standoff(chart, spin_axis, distance)
    R = mount_rotation(spin_axis)
    t = np.linspace(-6 * distance, 6 * distance, 6001)
    ext = []
    peak = 0.0
    for axis in (chart.u, chart.v):
        pts = t[:, None] * axis
        rho = surface_density(spec, off, R, pts, chart.n)
        i0 = len(t) // 2
        peak = float(rho[i0])
        if rho[i0] < density:
            dmax = distance * np.sqrt(rho[i0] / density) if rho[i0] > 0 else 0.0
            tilt = np.degrees(np.arccos(np.clip(abs(chart.n @ np.asarray(spin_axis)), 0, 1)))
            raise InputError(
                "distance", distance,
                f"a {chart.kind} face at {90 - tilt:.0f} deg to the scan plane gets {rho[i0]:.2f} < {density:g} points/m² "
                f"from {distance:g} m; fly at most {dmax:.1f} m from it or lower the density",
            )
        ok = rho >= density
        hi = i0 + (np.argmin(ok[i0:]) if not ok[i0:].all() else len(t) - i0)
        lo = i0 - (np.argmin(ok[i0::-1]) if not ok[i0::-1].all() else i0 + 1)
        ext.append(float(t[hi - 1] - t[lo + 1]))
    return FaceFootprint(ext[0], ext[1], peak)


# ------------------------------------------------------------------------------------------ mesh

@dataclass
class Cell:
    chart: int  # index into the chart list of its sub-graph
    i: int  # grid column (along u)
    j: int  # grid row (along v)
    uv: np.ndarray  # centre in chart coordinates
    size: tuple[float, float]  # (along u, along v)
    level: int = 0  # times split in four (a cell whose waypoint the clearance forbids is tried as its quarters)

    def quarters(self, chart: Chart) -> list[Cell]:
        """Its four quarters that overlap the face, one level finer (grid index 2i, 2i + 1 along u, as along v)."""
        import shapely

        h = np.array(self.size) / 2
        out = []
        for a in (0, 1):
            for b in (0, 1):
                uv = self.uv + (np.array([a, b]) - 0.5) * h
                box = shapely.box(*(uv - h / 2), *(uv + h / 2))
                if box.intersection(chart.shapely()).area > 1e-6 * h[0] * h[1]:
                    out.append(Cell(self.chart, 2 * self.i + a, 2 * self.j + b, uv, (float(h[0]), float(h[1])), self.level + 1))
        return out


def mesh_chart(chart_index: int, chart: Chart, cell_u: float, cell_v: float) -> list[Cell]:
    """Grid of cell_u x cell_v cells centred on the chart's bounding box; cells overlapping the face."""
    import shapely

    poly = chart.shapely()
    lo, hi = chart.polygon.min(axis=0), chart.polygon.max(axis=0)
    nu = max(1, int(np.ceil((hi[0] - lo[0]) / cell_u - 1e-9)))
    nv = max(1, int(np.ceil((hi[1] - lo[1]) / cell_v - 1e-9)))
    cu = (lo[0] + hi[0]) / 2 + (np.arange(nu) - (nu - 1) / 2) * cell_u
    cv = (lo[1] + hi[1]) / 2 + (np.arange(nv) - (nv - 1) / 2) * cell_v
    I, J = np.meshgrid(np.arange(nu), np.arange(nv), indexing="ij")
    I, J = I.ravel(), J.ravel()
    boxes = shapely.box(cu[I] - cell_u / 2, cv[J] - cell_v / 2, cu[I] + cell_u / 2, cv[J] + cell_v / 2)
    overlap = shapely.area(shapely.intersection(boxes, poly))
    keep = overlap > 1e-6 * cell_u * cell_v
    return [Cell(chart_index, int(i), int(j), np.array([cu[i], cv[j]]), (cell_u, cell_v)) for i, j in zip(I[keep], J[keep])]


def cells_cover(chart: Chart, cells: list[Cell], tol: float = 1e-6) -> bool:
    """Whether the union of the cells covers the chart's face."""
    import shapely

    boxes = [shapely.box(c.uv[0] - c.size[0] / 2, c.uv[1] - c.size[1] / 2, c.uv[0] + c.size[0] / 2, c.uv[1] + c.size[1] / 2) for c in cells]
    left = chart.shapely().difference(shapely.union_all(boxes)) if boxes else chart.shapely()
    return left.area <= tol * max(chart.shapely().area, 1.0)
