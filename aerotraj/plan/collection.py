"""Model-collection planning (paper, "Optimized Trajectory Generation"): the stages and their glue.

`plan_collection(building, lidar, ...)` runs, per sub-graph (sides, then roof), the stages

    unfold (unfold.py) -> mesh (unfold.py) -> graph (graph.py) -> route (tsp.solve_tsp) -> refold/path (here)

each a small function taking the previous stage's output, in the style of Fields2Cover's
decompose -> swaths -> route -> path with an `Objective` (graph.py). The LiDAR mount is fixed per
sub-tour: the sides with the spin axis vertical (scan plane horizontal, perpendicular to every
wall; legs along the walls are parallel), the roof with the spin axis horizontal and perpendicular
to the roof's dominant direction (the ridge, or the long side of the footprint's minimum rotated
rectangle), azimuth zero pointing down. Both tours start and end at the origin (loop closure).

Safety (aerotraj.plan.clearance): every waypoint and every straight leg stays at least
`distance - margin` from the building, and from its neighbours for a building of a block
(`aerotraj.world.neighbours.Among`; the default origin then is a ground point clear of them).
Waypoints are the cell centres refolded along the face's stand-off, pushed out where another face
is nearer (concave corners; aerotraj.plan.viewpoints, which also finds room for part of a cell
where its centre has none); an edge no safe path joins is left out of the graph.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

import numpy as np

from aerotraj.defaults import DEFAULT_DENSITY, DEFAULT_DISTANCE, DEFAULT_SPEED
from aerotraj.errors import InputError, require, require_finite
from aerotraj.limits import MAX_FACE_CELLS, MAX_TOUR_CELLS, check_building
from aerotraj.lidar import LidarSpec, Orientation, scan_footprint
from aerotraj.plan.clearance import Clearance, SafeConnector, crossing_top, face_plane, sample_legs
from aerotraj.plan.flightplan import FlightPlan, Segment, SubTour
from aerotraj.plan.effort import check_effort
from aerotraj.plan.graph import CellGraph, Objective, link_graph, neighbour_pairs, non_parallel, without
from aerotraj.plan.viewpoints import nearest_links, reach_cells
from aerotraj.plan.occlusion import SPACING as OCCLUSION_SPACING
from aerotraj.plan.occlusion import Sight, gap_viewpoints, seen_density
from aerotraj.plan.tsp_budget import TspBudget
from aerotraj.plan.unfold import (
    Chart,
    footprint_on_face,
    mesh_chart,
    roof_spin_axis,
    surface_density,
    unfold_roof,
    unfold_sides,
)

_VERTICAL = np.array([0.0, 0.0, 1.0])
ORIGIN_LINKS = 8  # cells the origin node is joined to directly
ORIGIN_REACH = 3.0  # x distance: how far around the building a default origin clear of its neighbours is looked for


@dataclass
class PlannerConfig:
    """Everything `plan_collection` takes besides the building and the LiDAR; saves to JSON."""

    density: float = DEFAULT_DENSITY  # points/m² per frame
    distance: float = DEFAULT_DISTANCE  # m from each face
    speed: float = DEFAULT_SPEED  # m/s
    parallel_penalty: float = 5.0  # lambda, metres per non-parallel edge
    margin: float = 2.0  # m: clearance >= distance - margin everywhere
    solver: str = "auto"
    tsp_budget: TspBudget = field(default_factory=TspBudget)  # work per TSP (counts, not seconds: repeatable plans)
    cell_fraction: float = 0.5  # cell = fraction x (scan length, scan width); the paper's 1/2
    neighbourhood: int = 8
    battery_s: float = 25 * 60.0  # flight time per battery; a longer plan returns for a swap
    max_cells: int | None = MAX_TOUR_CELLS  # cells a tour may have (plan.effort); None: no limit (plan --force)
    max_face_cells: int | None = MAX_FACE_CELLS  # both tours' cells x the faces (plan.effort); None: no limit

    def to_dict(self) -> dict:
        return asdict(self)


# ------------------------------------------------------------------------------------ clearance

def validate_inputs(building, lidar: LidarSpec, cfg: PlannerConfig):
    """Check the inputs; returns the scan footprint (parallel orientation) at the distance."""
    fp = np.asarray(building.footprint)
    require(fp.ndim == 2 and len(fp) >= 3, "footprint", fp.tolist(), "needs at least 3 points")
    check_building(building)
    for name in ("density", "distance", "speed", "margin", "parallel_penalty"):
        require_finite(name, getattr(cfg, name))
    require(cfg.density > 0, "density", cfg.density, "target density must be > 0 points/m²")
    require(0 <= cfg.margin < cfg.distance, "margin", cfg.margin, f"must be in [0, distance = {cfg.distance:g}) m")
    require(cfg.parallel_penalty >= 0, "parallel_penalty", cfg.parallel_penalty, "must be >= 0 m")
    require(0 < cfg.cell_fraction <= 1, "cell_fraction", cfg.cell_fraction, "must be in (0, 1]")
    require(cfg.neighbourhood in (4, 8), "neighbourhood", cfg.neighbourhood, "must be 4 or 8")
    require(isinstance(cfg.tsp_budget, TspBudget), "tsp_budget", cfg.tsp_budget, "must be a TspBudget (aerotraj.plan.tsp_budget)")
    require_finite("battery_s", cfg.battery_s)
    require(cfg.battery_s > 0, "battery_s", cfg.battery_s, "must be > 0 s")
    for name in ("max_cells", "max_face_cells"):
        v = getattr(cfg, name)
        require(v is None or v >= 1, name, v, "must be >= 1 or None (no limit)")
    return scan_footprint(lidar, cfg.distance, cfg.density, Orientation.PARALLEL, cfg.speed)


def default_origin(building, distance: float, clearance: Clearance | None = None) -> np.ndarray:
    """On the ground, `distance` outside the footprint's bounding-box corner (south-west); where that
    is nearer than `distance` to a surface `clearance` knows (a neighbour's, in a block), the point
    of a 1 m ground grid around the building that keeps `distance` from all of them and is nearest
    to the building."""
    fp = np.asarray(building.footprint)
    lo, hi = fp.min(axis=0), fp.max(axis=0)
    corner = np.array([lo[0] - distance, lo[1] - distance, building.base])
    if clearance is None or clearance.distance(corner)[0] >= distance:
        return corner
    reach = ORIGIN_REACH * distance
    gx, gy = np.meshgrid(np.arange(lo[0] - reach, hi[0] + reach, 1.0), np.arange(lo[1] - reach, hi[1] + reach, 1.0))
    ground = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, building.base)])
    ok = np.flatnonzero(clearance.distance(ground) >= distance)
    ok = ok[np.argsort(Clearance(getattr(building, "building", building)).distance(ground[ok]), kind="stable")]
    # ... and with the column above it clear up to the connector's crossing height (the climb to fly over)
    z = np.arange(building.base, crossing_top(building, distance) + distance, 1.0)
    for batch in np.array_split(ok, max(1, len(ok) // 64)):
        col = np.repeat(ground[batch], len(z), axis=0)
        col[:, 2] = np.tile(z, len(batch))
        clear = np.flatnonzero((clearance.distance(col) >= distance).reshape(len(batch), len(z)).all(axis=1))
        if len(clear):
            return ground[batch[clear[0]]]
    raise InputError("origin", None, f"no point on the ground within {reach:g} m of {building.name} is {distance:g} m from every "
                                     "building near it, up to the height flown over them; give the origin")


def mesh_stage(charts: list[Chart], spin_axis, lidar: LidarSpec, cfg: PlannerConfig):
    """Cells of every chart, sized by the density footprint on that face."""
    cells, sizes = [], []
    for k, c in enumerate(charts):
        f = footprint_on_face(lidar, c, spin_axis, cfg.distance, cfg.density)
        cu, cv = cfg.cell_fraction * f.length, cfg.cell_fraction * f.width
        sizes.append((f.length, f.width))
        cells += mesh_chart(k, c, cu, cv)
    return cells, sizes


def graph_stage(surface, charts, cells, spin_axis, origin, cfg, connector: SafeConnector, objective: Objective,
                lidar: LidarSpec, sight: Sight) -> CellGraph:
    """The tour's graph: the cells' waypoints, and viewpoints for what the building hides from them
    (`occlusion.gap_viewpoints`: the strip of a podium's roof behind its tower), each linked to its
    nearest waypoints."""
    require(len(cells) > 0, f"{surface}.cells", 0, "no cells to plan (empty faces)")
    cells, surf, wp, unreachable = reach_cells(charts, cells, spin_axis, cfg.distance, connector.clearance, connector.limit)
    require(len(cells) > 0, f"{surface}.cells", 0, f"no face can be scanned from {cfg.distance:g} m with the clearance; fly closer")
    pairs = [(i + 1, j + 1) for i, j in neighbour_pairs(cells, surf, cfg.neighbourhood)]
    pairs += nearest_links(wp, [k for k, c in enumerate(cells) if c.level > 0])
    gaps, gap_wp, hidden = gap_viewpoints(charts, wp, spin_axis, lidar, cfg.distance, cfg.density, connector.clearance, sight)
    if gaps:
        n = len(cells)
        cells = cells + gaps
        surf = np.vstack([surf, [charts[c.chart].to_3d(c.uv)[0] for c in gaps]])
        wp = np.vstack([wp, gap_wp])
        pairs = sorted(set(pairs + nearest_links(wp, range(n, len(cells)))))
    points = np.vstack([origin, wp])
    g = CellGraph(surface, spin_axis, charts, cells, points, surf, unreachable=unreachable, viewpoints=len(gaps), hidden=hidden)
    # The origin links to its nearest cells; the closure reaches the rest through the graph.
    near = np.argsort(np.linalg.norm(wp - origin, axis=1))[:ORIGIN_LINKS]
    pairs += [(0, int(k) + 1) for k in near]
    lost = link_graph(g, pairs, connector, objective)
    return without(g, lost, objective) if lost else g


def route_stage(graph: CellGraph, cfg: PlannerConfig):
    """TSP over the metric closure (penalties folded into the costs)."""
    from aerotraj.plan.tsp import solve_tsp

    return solve_tsp(graph.cost, method=cfg.solver, budget=cfg.tsp_budget)


def path_stage(graph: CellGraph, order: list[int]) -> tuple[np.ndarray, list[Segment]]:
    """Closed tour origin -> ... -> origin as waypoints with a label per leg."""
    nodes = [0]
    for a, b in zip(order, list(order[1:]) + [0]):
        nodes += graph.path(a, b)[1:]
    pts, segs = [graph.points[0]], []
    for a, b in zip(nodes[:-1], nodes[1:]):
        chain = np.vstack([graph.leg(a, b), graph.points[b]])
        for q in chain:
            d = q - pts[-1]
            if np.linalg.norm(d) < 1e-6:  # a via point on a waypoint: no leg
                continue
            if a == 0 or b == 0:
                segs.append(Segment("transit", "transit"))
            else:
                segs.append(Segment(graph.surface, "perpendicular" if non_parallel(d, graph.spin_axis) else "parallel"))
            pts.append(q)
    return np.array(pts), segs


# ------------------------------------------------------------------------------ battery swaps

def _polyline_length(p: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


# long: one pass over the legs that carries the battery budget and the swap legs along; split, its state would travel between helpers
def split_for_battery(plan: FlightPlan, connector: SafeConnector, battery_s: float) -> FlightPlan:
    """Cut each sub-tour into battery-sized parts (paper, "Discussion": return to the origin, swap
    the battery, resume). Greedy along the tour: before a leg that would leave too little time to
    get back, the drone returns from its current waypoint to the origin (SafeConnector, so the
    clearance holds), lands, and the next part flies back to that waypoint and goes on. Every part
    is its own sub-tour from and to the origin with the tour's mount (a SLAM session with loop
    closure at the origin, like a recalibration). The battery carries over from one sub-tour to the
    next (both meet at the origin); when the next one does not fit in what is left, the swap happens
    there, at no extra flight. Time is FlightPlan.duration's: length / speed. A plan that fits is
    returned unchanged."""
    require(battery_s > 0, "battery_s", battery_s, "must be > 0 s")
    if plan.duration <= battery_s:
        return plan
    origin = np.asarray(plan.origin, float)
    transit = Segment("transit", "transit")
    wps, segs, tours, swaps = [origin], [], [], []
    t = 0.0  # flight time on the current battery
    used = []  # flight time of each battery

    def append(points, labels):
        for q, lab in zip(points, labels):
            if np.linalg.norm(q - wps[-1]) > 1e-6:
                wps.append(q)
                segs.append(lab)

    for tour in plan.tours:
        pts = plan.waypoints[tour.first : tour.last + 1]
        labels = plan.segments[tour.first : tour.last]
        v = tour.speed
        home = lambda p: np.vstack([p, connector.via(p, origin), origin])  # noqa: E731
        part, first, legs = 0, len(wps) - 1, 0
        if t > 0 and t + float(plan.leg_lengths[tour.first : tour.last].sum()) / v > battery_s:
            swaps.append(wps[-1].round(3).tolist())  # at the origin, between two sub-tours
            used.append(t)
            t = 0.0
        if np.linalg.norm(pts[0] - origin) > 1e-6:  # a tour that does not start at the origin: fly there first
            lead = np.vstack([origin, connector.via(origin, pts[0]), pts[0]])
            append(lead[1:], [transit] * (len(lead) - 1))
            t = _polyline_length(lead) / v
        for i in range(len(pts) - 1):
            a, b = pts[i], pts[i + 1]
            leg = float(np.linalg.norm(b - a)) / v
            back = _polyline_length(home(b)) / v
            if t + leg + back > battery_s and legs > 0:
                ret = home(a)
                append(ret[1:], [transit] * (len(ret) - 1))
                tours.append(SubTour(f"{tour.name}-{part + 1}", tour.surface, first, len(wps) - 1, tour.spin_axis, tour.azimuth_zero, v))
                swaps.append(a.round(3).tolist())
                used.append(t + _polyline_length(ret) / v)
                part, first, legs = part + 1, len(wps) - 1, 0
                out = np.vstack([origin, connector.via(origin, a), a])
                append(out[1:], [transit] * (len(out) - 1))
                t = _polyline_length(out) / v
            if t + leg + back > battery_s:
                need = t + leg + back
                raise InputError("battery_s", battery_s, f"a leg of the {tour.name} tour needs {need:.0f} s from the origin and back "
                                                         f"(battery_s >= {need:.0f} s)")
            append([b], [labels[i]])
            t += leg
            legs += 1
        if np.linalg.norm(wps[-1] - origin) > 1e-6:
            ret = home(wps[-1])
            append(ret[1:], [transit] * (len(ret) - 1))
            t += _polyline_length(ret) / v
        name = tour.name if part == 0 else f"{tour.name}-{part + 1}"
        tours.append(SubTour(name, tour.surface, first, len(wps) - 1, tour.spin_axis, tour.azimuth_zero, v))
    out = FlightPlan(np.array(wps), segs, tours, yaw=plan.yaw, speed=plan.speed, origin=origin, meta=dict(plan.meta))
    out.meta.update(length_m=out.length, duration_s=out.duration, battery={
        "battery_s": battery_s, "swaps": len(swaps), "swap_at": swaps, "battery_flight_s": [round(u, 1) for u in used + [t]]})
    return out


@dataclass
class CollectionRun:
    """What the stages made: the plan, and per sub-graph the graph (charts, cells) and the TSP result."""

    plan: FlightPlan
    graphs: list[CellGraph]
    tours: list  # TourResult per sub-graph
    connector: SafeConnector | None = None  # for re-plans (battery splits of plan_remaining)


def run_collection(building, lidar: LidarSpec, cfg: PlannerConfig, origin=None, progress=None) -> CollectionRun:
    """The stages for both sub-graphs (sides, then roof), each a tour from and back to the origin,
    once the tours' size is within `cfg.max_cells` and `cfg.max_face_cells` (`plan.effort`). `progress(surface, cells)`, when
    given, hears each tour's size before its graph is built and its route solved."""
    t0 = time.perf_counter()
    fp = validate_inputs(building, lidar, cfg)
    check_effort(building, lidar, cfg)
    clearance = Clearance(building)
    origin = default_origin(building, cfg.distance, clearance) if origin is None else np.asarray(origin, float).reshape(3)
    limit = cfg.distance - cfg.margin
    require(clearance.distance(origin)[0] >= limit, "origin", origin.tolist(), f"must be at least distance - margin = {limit:g} m from the building")
    connector = SafeConnector(building, clearance, cfg.distance, cfg.margin)
    sight = Sight(building)
    objective = Objective(cfg.parallel_penalty)
    roof_axis = roof_spin_axis(building)
    stages = [("sides", unfold_sides(building), _VERTICAL, np.array([1.0, 0.0, 0.0])),
              ("roof", unfold_roof(building, roof_axis), roof_axis, np.array([0.0, 0.0, -1.0]))]
    waypoints, segments, subtours, graphs, results, meta_tours = [], [], [], [], [], {}
    for surface, charts, axis, zero in [s for s in stages if s[1]]:
        cells, sizes = mesh_stage(charts, axis, lidar, cfg)
        if progress is not None:
            progress(surface, len(cells))
        g = graph_stage(surface, charts, cells, axis, origin, cfg, connector, objective, lidar, sight)
        tour = route_stage(g, cfg)
        pts, segs = path_stage(g, tour.order)
        first = len(waypoints) - 1 if waypoints else 0
        waypoints = list(pts) if not waypoints else waypoints + list(pts[1:])
        segments += segs
        subtours.append(SubTour(surface, surface, first, len(waypoints) - 1, tuple(map(float, axis)), tuple(map(float, zero)), cfg.speed))
        lengths = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        meta_tours[surface] = {
            **g.summary(),
            "face_footprints_m": [[round(a, 3), round(b, 3)] for a, b in sizes],
            "unreachable_cells": [{"chart": c.chart, "kind": g.charts[c.chart].kind, "uv": c.uv.round(2).tolist(),
                                   "size": [round(x, 2) for x in c.size]} for c in g.unreachable],
            "occlusion": {"viewpoints": g.viewpoints, "hidden_samples": g.hidden, "sample_spacing_m": OCCLUSION_SPACING},
            "tsp": {k: v for k, v in tour.to_dict().items() if k != "order"},
            "objective": objective.evaluate(lengths, [s.orientation == "perpendicular" for s in segs]),
            "length_m": float(lengths.sum()),
            "duration_s": float(lengths.sum() / cfg.speed),
        }
        graphs.append(g)
        results.append(tour)
    plan = split_for_battery(FlightPlan(np.array(waypoints), segments, subtours, yaw=0.0, speed=cfg.speed, origin=origin),
                             connector, cfg.battery_s)
    plan.meta = {
        **plan.meta,
        "kind": "collection",
        "building": building.name,
        "lidar": lidar.name,
        "config": cfg.to_dict(),
        "scan_width_m": fp.scan_width,
        "scan_length_m": fp.scan_length,
        "tours": meta_tours,
        "length_m": plan.length,
        "duration_s": plan.duration,
        "parallel_fraction": plan.parallel_fraction(),
        "planning_s": time.perf_counter() - t0,
    }
    return CollectionRun(plan, graphs, results, connector)


def plan_collection(
    building,
    lidar: LidarSpec,
    density: float = DEFAULT_DENSITY,
    distance: float = DEFAULT_DISTANCE,
    speed: float = DEFAULT_SPEED,
    parallel_penalty: float = 5.0,
    origin=None,
    solver: str = "auto",
    margin: float = 2.0,
    **options,
) -> FlightPlan:
    """Minimum-length model-collection plan: a sides tour then a roof tour, both from the origin.

    `options` are the other `PlannerConfig` fields (tsp_budget, cell_fraction, neighbourhood).
    """
    cfg = PlannerConfig(density=density, distance=distance, speed=speed, parallel_penalty=parallel_penalty,
                        margin=margin, solver=solver, **options)
    return run_collection(building, lidar, cfg, origin).plan


# ------------------------------------------------------------------------------------- coverage

def surface_samples(faces: list, cell: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Centres (and normals) of the cell x cell cells on every one of `faces` (a building's `faces()`,
    or a part's)."""
    import shapely

    pts, normals = [], []
    for f in faces:
        o, B, n, poly = face_plane(f)
        lo, hi = np.asarray(poly.bounds[:2]), np.asarray(poly.bounds[2:])
        gu, gv = np.meshgrid(np.arange(lo[0] + cell / 2, hi[0], cell), np.arange(lo[1] + cell / 2, hi[1], cell), indexing="ij")
        uv = np.column_stack([gu.ravel(), gv.ravel()])
        uv = uv[shapely.contains_xy(poly, uv[:, 0], uv[:, 1])]
        pts.append(o + uv @ B)
        normals.append(np.repeat(n[None], len(uv), axis=0))
    return np.vstack(pts), np.vstack(normals)


def analytic_coverage(plan: FlightPlan, faces: list, lidar: LidarSpec, step: float | None = None, cell: float = 1.0,
                      sight: Sight | None = None) -> np.ndarray:
    """Best single-frame density each 1 m² cell of `faces` gets along the plan: no occlusion, or
    with `sight` none where the building stands between the frame and the cell.

    Frames are taken every `step` m along the legs (default: the LiDAR's frame spacing at the speed).
    """
    pts, normals = surface_samples(faces, cell)
    best = np.zeros(len(pts))
    for t in plan.tours:
        R = t.rotation()
        poses = sample_legs(plan.waypoints[t.first : t.last + 1], step or t.speed / lidar.rate_hz)
        for chunk in np.array_split(poses, max(1, len(poses) // 200)):
            rho = (surface_density(lidar, chunk[:, None, :], R, pts[None], normals[None]) if sight is None
                   else seen_density(lidar, sight, chunk, R, pts, normals))
            best = np.maximum(best, rho.max(axis=0))
    return best
