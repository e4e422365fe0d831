"""A LOD2 solid moved onto a collected point model: one robust plane fit per wall, per roof face
and for the ground around the building.

Each surface keeps its place in the solid and only its plane moves, so the result is closed
whatever the fits say (`aerotraj.model.lod2`): a wall's vertical plane moves its footprint side
(the footprint's corners are where neighbouring sides' lines meet), a roof face's plane is refitted
(the roof is the lower envelope of the planes over the new footprint, so ridges, hips and eaves
follow), the base is the ground's height around the footprint.

Points for a surface are those over (walls: beside) its face, away from its edges (eaves, ridges
and corners mix faces), within `search` of its current plane. The fit is trimmed least squares:
a sloped face starts from the RANSAC plane of those points, then the plane is shifted to
where most of them are (the mode of the offsets: a height wrong by metres is found), then
refitted to the points within shrinking thresholds, the last one a multiple of the residuals'
robust spread, so roof clutter, facade details, trees and the neighbours' returns drop out. A fit
is kept only with enough points over enough of the face and a turn of at most `max_tilt`; a
horizontal plane stays horizontal. Two passes: the second, within 0.5 m, on the solid the first made.

A building of several parts (`refine_parts`) fits each part so, to the points of its region (its
footprint with the ground around it, its height range): only the pieces of its faces that the other
parts leave exposed (`aerotraj.world.parts.exposed`) take points, so a face the parts share (the
podium's roof under the tower, the walls two blocks have in common) is not fitted, and a part
standing on another finds its base on the roof around it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from aerotraj.errors import require
from aerotraj.model.lod2 import Lod2

_CELL = 0.5  # m: the grid on which a face's coverage by its points is counted


@dataclass(frozen=True)
class FitConfig:
    search: float = 2.0  # m from a surface's first plane where its points may lie
    edge_margin: float = 0.4  # m inside a face's edges where points are left out
    min_points: int = 30
    min_cover: float = 0.3  # share of a face's cells (0.5 m) that its points must reach
    max_tilt: float = math.radians(15.0)  # largest turn of a face's plane
    wall_foot: float = 1.0  # m above the base where wall points start (ground, plants, cars below)
    wall_gap: float = 0.5  # m below the eave where wall points stop (the roof's edge)
    ground_ring: tuple[float, float] = (1.0, 4.0)  # m out from the footprint: the ground around it
    max_points: int = 250_000  # the points around the building are thinned to this many first (seeded)
    passes: int = 2

    def __post_init__(self):
        for k in ("search", "edge_margin", "wall_foot", "wall_gap"):
            require(getattr(self, k) > 0, k, getattr(self, k), "must be > 0 m")
        require(0 < self.min_cover <= 1, "min_cover", self.min_cover, "must be in (0, 1]")
        require(0 < self.max_tilt < math.pi / 2, "max_tilt", self.max_tilt, "must be in (0, pi/2) rad")
        require(self.min_points >= 3, "min_points", self.min_points, "must be >= 3")
        require(0 <= self.ground_ring[0] < self.ground_ring[1], "ground_ring", self.ground_ring, "must be (inner, outer) m with inner < outer")


def trimmed_fit(X: np.ndarray, y: np.ndarray, beta: np.ndarray, search: float) -> tuple[np.ndarray, np.ndarray] | None:
    """y ~ X @ beta, robustly, from the start `beta` (its last column being the offset): the
    points within `search` of the start, its offset moved by their median residual, then least
    squares on the points within 1.0, 0.5, 0.25 m and finally 3 robust sigmas (at least 3 cm).
    (beta, inlier mask over all points), or None with under 3 points in the search window."""
    r = y - X @ beta
    near = np.abs(r) < search
    if near.sum() < max(3, X.shape[1]):
        return None
    beta = beta.copy()
    beta[-1] += _mode(r[near])
    inl = near
    for thr in (1.0, 0.5, 0.25, None):
        r = y - X @ beta
        if thr is None:
            thr = max(3.0 * 1.4826 * float(np.median(np.abs(r[inl] - np.median(r[inl])))), 0.03)
        cand = near & (np.abs(r) < thr)
        if cand.sum() < max(3, X.shape[1]):
            break
        inl = cand
        beta = np.linalg.lstsq(X[inl], y[inl], rcond=None)[0]
    return beta, inl


def _mode(r: np.ndarray, bin_m: float = 0.1) -> float:
    """The densest residual (0.1 m bins, smoothed over three): where most of the surface's points
    are, however many clutter points lie to one side."""
    edges = np.arange(r.min(), r.max() + 2 * bin_m, bin_m)
    counts = np.convolve(np.histogram(r, edges)[0], np.ones(3), mode="same")
    k = int(np.argmax(counts))
    return float(np.median(r[(r >= edges[k] - bin_m) & (r < edges[k + 1] + bin_m)]))


def _cover(uv: np.ndarray, area: float) -> float:
    """Share of a face of `area` m² whose 0.5 m cells hold at least one of the points (uv, in its plane)."""
    if not len(uv) or area <= 0:
        return 0.0
    cells = np.unique(np.floor(uv / _CELL).astype(np.int64), axis=0)
    return min(1.0, len(cells) * _CELL**2 / area)


def _fit_roof(m: Lod2, pts: np.ndarray, search: float, cfg: FitConfig, shown) -> tuple[np.ndarray, list[float]]:
    """The roof planes refitted face by face (on the face's exposed pieces, `shown(face)`); the
    inliers' residuals' RMS per face fitted."""
    import shapely
    from shapely.geometry import Polygon

    planes, fits = m.planes.copy(), []
    plan = lambda f: Polygon(f.polygon[:, :2], [h[:, :2] for h in f.holes])  # noqa: E731
    regions = [(f, shapely.union_all([plan(g) for g in shown(f)]).buffer(-cfg.edge_margin)) for f in m.roof_faces()]
    for face, region in regions:
        if region.is_empty:
            continue
        at = np.abs(face.polygon[:, :2] @ planes[:, :2].T + planes[:, 2] - face.polygon[:, 2:3]).sum(axis=0)
        i = int(np.argmin(at))  # the plane this face lies in
        sel = pts[shapely.contains_xy(region, pts[:, 0], pts[:, 1])]
        level = not planes[i, :2].any()
        X = np.ones((len(sel), 1)) if level else np.column_stack([sel[:, :2], np.ones(len(sel))])
        start = planes[i, 2:] if level else _ransac_start(sel, planes[i], search)
        got = trimmed_fit(X, sel[:, 2], start, search)
        if got is None or got[1].sum() < cfg.min_points or _cover(sel[got[1], :2], region.area) < cfg.min_cover:
            continue
        new = np.array([0.0, 0.0, got[0][0]]) if level else got[0]
        n0, n1 = (np.array([-p[0], -p[1], 1.0]) / math.hypot(p[0], p[1], 1.0) for p in (planes[i], new))
        if math.acos(min(1.0, float(n0 @ n1))) > cfg.max_tilt:
            continue
        planes[i] = new
        r = sel[got[1], 2] - X[got[1]] @ got[0]
        fits.append(float(np.sqrt(np.mean(r**2))))
    return planes, fits


def _ransac_start(pts: np.ndarray, plane: np.ndarray, search: float) -> np.ndarray:
    """The plane (a, b, c) with the most of the points within `search` of `plane` on it (RANSAC,
    seeded): a face whose slope is off still starts on itself, not on a box standing on it."""
    from aerotraj.recon.surfaces import segment_plane

    near = pts[np.abs(pts[:, 2] - pts[:, :2] @ plane[:2] - plane[2]) < search]
    if len(near) < 3:
        return plane
    (a, b, c, d), _ = segment_plane(near, 0.1, 200, np.random.default_rng(0))
    return np.array([-a / c, -b / c, -d / c]) if abs(c) > 0.3 else plane


def _wall_line(p, q, pts: np.ndarray, z_lo: float, z_hi: float, pieces: list, search: float, cfg: FitConfig):
    """The fitted (offset at p, slope along p->q) of side p->q's wall outwards, or None; `pieces`:
    the wall's exposed faces, whose points (between z_lo and z_hi, away from the corners) it fits."""
    import shapely

    d = q - p
    L = float(np.linalg.norm(d))
    t, n = d / L, np.array([d[1], -d[0]]) / L
    if z_hi - z_lo <= 0 or L <= 2 * cfg.edge_margin:
        return None
    uz = lambda r: np.column_stack([(r[:, :2] - p) @ t, r[:, 2]])  # noqa: E731
    shown = shapely.union_all([shapely.Polygon(uz(f.polygon), [uz(h) for h in f.holes]) for f in pieces])
    band = shown.intersection(shapely.box(cfg.edge_margin, z_lo, L - cfg.edge_margin, z_hi))
    rel = pts[:, :2] - p
    u, s = rel @ t, rel @ n
    sel = shapely.contains_xy(band, u, pts[:, 2])
    if sel.sum() < cfg.min_points:
        return None
    X = np.column_stack([u[sel], np.ones(int(sel.sum()))])
    got = trimmed_fit(X, s[sel], np.zeros(2), search)
    if got is None or got[1].sum() < cfg.min_points:
        return None
    area = band.area
    if _cover(np.column_stack([u[sel][got[1]], pts[sel, 2][got[1]]]), area) < cfg.min_cover or abs(got[0][0]) > math.tan(cfg.max_tilt):
        return None
    return float(got[0][1]), float(got[0][0])


def _moved_ring(ring: np.ndarray, lines: list) -> np.ndarray:
    """Each corner where its two sides' moved lines meet (`lines[k]`: side k's (offset, slope)
    outwards, None for unmoved); between near-parallel sides the corner moves by their mean offset."""
    m = len(ring)
    sides = []
    for k in range(m):
        d = ring[(k + 1) % m] - ring[k]
        L = float(np.linalg.norm(d))
        t, n = d / L, np.array([d[1], -d[0]]) / L
        s0, slope = lines[k] or (0.0, 0.0)
        sides.append((ring[k] + s0 * n, t + slope * n, n, s0, slope, L))
    out = []
    for k in range(m):
        Pj, Dj, Nj, s0j, slj, Lj = sides[k - 1]  # the side ending at corner k
        Pk, Dk, Nk, s0k, _, _ = sides[k]
        sin = abs(Dj[0] * Dk[1] - Dj[1] * Dk[0]) / (np.linalg.norm(Dj) * np.linalg.norm(Dk))
        if sin < 0.1:
            out.append(ring[k] + 0.5 * ((s0j + slj * Lj) * Nj + s0k * Nk))
        else:
            a = np.linalg.solve(np.column_stack([Dj, -Dk]), Pk - Pj)
            out.append(Pj + a[0] * Dj)
    return np.array(out)


def _rigid(rings: tuple, lines: list, centre: np.ndarray) -> tuple[float, np.ndarray] | None:
    """The small turn (rad, about `centre`) and shift (2,) that best explain the fitted walls'
    lines (each side's offset at both ends, weighted by its length), or None when the fitted sides
    do not pin down all three."""
    A, y = [], []
    for ring, ring_lines in zip(rings, lines):
        for k, line in enumerate(ring_lines):
            if line is None:
                continue
            d = ring[(k + 1) % len(ring)] - ring[k]
            L = float(np.linalg.norm(d))
            n = np.array([d[1], -d[0]]) / L
            lever = n @ (np.array([[0.0, -1.0], [1.0, 0.0]]) @ (ring[k] - centre))
            for u in (0.0, L):  # a turn by w moves side k's line outwards by w * (lever - u)
                A.append(math.sqrt(L) * np.array([lever - u, n[0], n[1]]))
                y.append(math.sqrt(L) * (line[0] + line[1] * u))
    if len(A) < 3 or np.linalg.matrix_rank(np.array(A), tol=1e-3 * max(1.0, np.abs(A).max())) < 3:
        return None
    w, tx, ty = np.linalg.lstsq(np.array(A), np.array(y), rcond=None)[0]
    return float(w), np.array([tx, ty])


def _moved_rigidly(m: Lod2, w: float, t: np.ndarray, centre: np.ndarray) -> Lod2:
    """`m` turned by w about `centre` and shifted by t (its roof planes with it)."""
    R = np.array([[math.cos(w), -math.sin(w)], [math.sin(w), math.cos(w)]])
    move = lambda r: (r - centre) @ R.T + centre + t  # noqa: E731
    g = m.planes[:, :2] @ R.T  # z = g.x + c becomes z = (R g).x' + c - (R g).(centre + t - R centre)
    c = m.planes[:, 2] - g @ (centre + t - R @ centre)
    return replace(m, footprint=move(m.footprint), holes=tuple(move(h) for h in m.holes), planes=np.column_stack([g, c]))


def _fit_walls(m: Lod2, pts: np.ndarray, search: float, cfg: FitConfig, shown) -> tuple[Lod2, int]:
    """`m` with its walls on their fitted lines, and how many were fitted: first the turn and
    shift that the fitted walls share (the whole solid moves: a model placed differently from the
    recon flight), then each fitted side onto its own line where that leaves a valid footprint
    for this roof (convex for several roof planes)."""
    from shapely.geometry import Polygon

    rings = (m.footprint, *m.holes)
    walls = iter(m.wall_faces())  # one per side, the rings' sides in order
    lines = []
    for ring in rings:
        ring_lines = []
        for k in range(len(ring)):
            p, q = ring[k], ring[(k + 1) % len(ring)]
            z_hi = float((m.planes[:, :2] @ np.stack([p, q]).T + m.planes[:, 2:]).min()) - cfg.wall_gap
            ring_lines.append(_wall_line(p, q, pts, m.base + cfg.wall_foot, z_hi, shown(next(walls)), search, cfg))
        lines.append(ring_lines)
    fitted = sum(x is not None for r in lines for x in r)
    centre = np.asarray(m.polygon.centroid.coords[0])
    rigid = _rigid(rings, lines, centre)
    if rigid is not None:
        w, t = rigid
        m = _moved_rigidly(m, w, t, centre)
        # What each fitted side still lacks after the common move (to first order in the turn).
        lines = [[None if x is None else (x[0] - _rigid_offset(ring, k, w, t, centre), x[1] + w) for k, x in enumerate(rl)]
                 for ring, rl in zip(rings, lines)]
    moved = [_moved_ring(ring, rl) for ring, rl in zip((m.footprint, *m.holes), lines)]
    new = Polygon(moved[0], moved[1:])
    ok = new.is_valid and 0.8 < new.area / m.polygon.area < 1.25
    if ok and len(m.planes) > 1:
        ok = new.convex_hull.area - new.area <= 1e-6 * new.area
    return (replace(m, footprint=moved[0], holes=tuple(moved[1:])) if ok else m), fitted


def _rigid_offset(ring: np.ndarray, k: int, w: float, t: np.ndarray, centre: np.ndarray) -> float:
    """How far the turn w and shift t move side k's line outwards at its start."""
    d = ring[(k + 1) % len(ring)] - ring[k]
    n = np.array([d[1], -d[0]]) / np.linalg.norm(d)
    return float(n @ (w * (np.array([[0.0, -1.0], [1.0, 0.0]]) @ (ring[k] - centre)) + t))


def _fit_base(m: Lod2, pts: np.ndarray, search: float, cfg: FitConfig) -> float | None:
    """The ground's height in the ring around the footprint, or None without enough of it."""
    import shapely

    ring = m.polygon.buffer(cfg.ground_ring[1], join_style="mitre").difference(m.polygon.buffer(cfg.ground_ring[0], join_style="mitre"))
    sel = pts[shapely.contains_xy(ring, pts[:, 0], pts[:, 1])]
    got = trimmed_fit(np.ones((len(sel), 1)), sel[:, 2], np.array([m.base]), search)
    if got is None or got[1].sum() < cfg.min_points:
        return None
    return float(got[0][0])


def refine(model: Lod2, points: np.ndarray | None, config: FitConfig | None = None) -> Lod2:
    """`model` (a building of one part) fitted to `points`: `refine_parts` of it alone."""
    return refine_parts([model], points, config)[0]


def refine_parts(models: list[Lod2], points: np.ndarray | None, config: FitConfig | None = None) -> list[Lod2]:
    """The parts of one building (`aerotraj.model.lod2.lod2_models`), each with its walls, roof
    planes and base fitted to `points` (N,3, ENU; the collected model around the building) where
    the other parts (as given) leave its faces exposed; each one's `figures` gains how many of its
    exposed walls and roof faces were fitted and the roof fits' residual RMS."""
    cfg = config or FitConfig()
    pts = np.zeros((0, 3)) if points is None else np.asarray(points, float).reshape(-1, 3)
    return [_refine(i, tuple(models), pts, cfg) for i in range(len(models))]


def _refine(i: int, parts: tuple[Lod2, ...], pts: np.ndarray, cfg: FitConfig) -> Lod2:
    """Part `i` of `parts` fitted to the points of its region (see `refine_parts`)."""
    import shapely

    from aerotraj.world.parts import exposed

    model = parts[i]
    shown = lambda f: exposed(f, i, parts[:i] + (model,) + parts[i + 1:])  # noqa: E731
    walls0, roofs0 = (sum(bool(shown(f)) for f in faces) for faces in (model.wall_faces(), model.roof_faces()))
    zone = model.polygon.buffer(cfg.ground_ring[1] + cfg.search, join_style="mitre")
    lo, hi = np.reshape(zone.bounds, (2, 2))
    box = np.all((pts[:, :2] > lo) & (pts[:, :2] < hi), axis=1) & (pts[:, 2] > model.base - cfg.search) & (pts[:, 2] < model.top + cfg.search)
    pts = pts[box]
    pts = pts[shapely.contains_xy(zone, pts[:, 0], pts[:, 1])]
    if len(pts) > cfg.max_points:
        pts = pts[np.random.default_rng(0).choice(len(pts), cfg.max_points, replace=False)]
    walls = roofs = 0
    base_fitted, fits = False, []
    for k in range(cfg.passes):
        search = cfg.search if k == 0 else min(cfg.search, 0.5)
        base = _fit_base(model, pts, search, cfg)
        if base is not None:
            model, base_fitted = replace(model, base=base), True
        if model.free is not None:  # skeleton faces: their planes and the walls under them move together, not fitted here
            continue
        model, walls = _fit_walls(model, pts, search, cfg, shown)
        planes, fits = _fit_roof(model, pts, search, cfg, shown)
        model = replace(model, planes=planes)
        roofs = len(fits)
    figures = {**model.figures, "lod2Points": int(len(pts)), "lod2FittedWalls": f"{walls}/{walls0}",
               "lod2FittedRoofFaces": f"{roofs}/{roofs0}", "lod2BaseFitted": base_fitted,
               "lod2RoofFitRms": round(float(np.sqrt(np.mean(np.square(fits)))), 4) if fits else None}
    return replace(model, figures=figures)
