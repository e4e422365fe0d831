"""`aerotraj bench recon`: per-frame time on one core and boundary scores per building, paper beside.

Two kinds of input: stitched clouds sampled from buildings seen from above (`synthetic_cloud`:
roof surfaces, bumpy ground, noisy tree crowns; no simulator needed), and, when the simulator and
the recon planner are there, real simulated recon flights (OS1-64, 60 m above the roofs, 4 m/s).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, as the goal is stated

import numpy as np  # noqa: E402

from aerotraj.defaults import DEFAULT_LIDAR

PAPER = {"accuracy_m": 1.42, "completeness_m": 1.25, "ms_per_frame": 93.0, "note": "real-world, 70x60x20 m building, GPU normals"}
GOAL = {"accuracy_m": 0.5, "completeness_m": 0.5, "eave_m": 0.5, "ms_per_frame": 30.0}


def synthetic_cloud(buildings, trees=(), area=None, density: float = 6.0, noise: float = 0.03, seed: int = 0) -> np.ndarray:
    """Points (N, 3) seen from straight above: the roof where a building stands, else the ground
    (gentle bumps) and, under a tree crown (x, y, radius, top), a rough crown surface.
    `area` = (xmin, ymin, xmax, ymax); default: the buildings' extent plus 20 m."""
    import shapely

    rng = np.random.default_rng(seed)
    if area is None:
        b = np.array([shapely.Polygon(bd.footprint).bounds for bd in buildings] + [[t[0] - t[2], t[1] - t[2], t[0] + t[2], t[1] + t[2]] for t in trees])
        area = (b[:, 0].min() - 20, b[:, 1].min() - 20, b[:, 2].max() + 20, b[:, 3].max() + 20)
    x0, y0, x1, y1 = area
    n = int(density * (x1 - x0) * (y1 - y0))
    xy = rng.uniform([x0, y0], [x1, y1], size=(n, 2))
    z = 0.3 * np.sin(xy[:, 0] / 17.0) * np.cos(xy[:, 1] / 23.0) + rng.normal(0, 0.05, n)
    for bd in buildings:
        inside = shapely.contains_xy(bd.polygon, xy[:, 0], xy[:, 1])
        z[inside] = bd.roof_z(xy[inside, 0], xy[inside, 1])
    for tx, ty, r, top in trees:
        d = np.hypot(xy[:, 0] - tx, xy[:, 1] - ty)
        crown = d < r
        # A rough dome: leaves at random depth below the crown surface.
        dome = top - (top * 0.4) * (d[crown] / r) ** 2 - rng.exponential(0.6, crown.sum())
        z[crown] = np.maximum(z[crown], dome)
    return np.column_stack([xy, z + rng.normal(0, noise, n)])


def example_buildings():
    """A small campus: flat rectangle, L-shape, courtyard, gabled, hipped, pyramidal (ENU metres)."""
    from aerotraj.world.building import Building

    sq = lambda x, y, w, h: np.array([[x, y], [x + w, y], [x + w, y + h], [x, y + h]], float)  # noqa: E731
    return [
        Building("flat", sq(0, 0, 30, 20), 12.0),
        Building("l-shape", np.array([[50, 0], [80, 0], [80, 12], [62, 12], [62, 30], [50, 30]], float), 9.0),
        Building("courtyard", sq(0, 40, 36, 36), 15.0, holes=(sq(10, 50, 16, 16)[::-1],)),
        Building("gabled", sq(50, 45, 24, 12), 6.0, "gabled", 4.0, 0.0),
        Building("hipped", sq(90, 40, 20, 14), 7.0, "hipped", 3.5, 0.0),
        Building("pyramidal", sq(95, 5, 14, 14), 8.0, "pyramidal", 4.0, 0.0),
    ]


def example_trees():
    return [(40.0, 10.0, 4.0, 9.0), (44.0, 60.0, 5.0, 12.0), (85.0, 28.0, 3.5, 8.0), (120.0, 70.0, 6.0, 14.0), (-10.0, 30.0, 4.0, 10.0)]


def match(found, truth) -> list[dict]:
    """Per true building: the found building overlapping it most (intersection over union: a
    podium's footprint takes in the tower standing on it, which the tower's own matches better),
    with boundary and eave scores; buildings of parts (a tiered roof) are matched part by part."""
    from aerotraj.recon.metrics import boundary_scores

    found, truth = ([p for b in bs for p in b.parts] for bs in (found, truth))
    out = []
    for t in truth:
        best = max(found, key=lambda f: f.polygon.intersection(t.polygon).area / f.polygon.union(t.polygon).area, default=None)
        if best is None or best.polygon.intersection(t.polygon).area <= 0:
            out.append({"name": t.name, "found": False})
            continue
        s = boundary_scores([best.polygon], [t.polygon])
        out.append(
            {
                "name": t.name,
                "found": True,
                **{k: round(v, 3) for k, v in s.items()},
                "eave_error_m": round(best.height - t.height, 3),
                "roof_shape": best.roof_shape,
                "true_shape": t.roof_shape,
                "roof_height_error_m": round(best.roof_height - t.roof_height, 3),
            }
        )
    return out


# The flights' scenes (`run`'s default table): the paper's kinds of building, one per roof shape,
# issue 23's pitched roofs on L, T, U and courtyard footprints, a building of parts, and scenes of several.
FLIGHT_PRESETS = ("small-rect", "gabled", "l-shape", "courtyard", "hipped", "pyramidal", "skillion", "gambrel", "mansard",
                  "l-hipped", "t-gabled", "u-hipped", "courtyard-hipped", "tower-on-podium", "neighbourhood", "campus")


def run(presets: str = "", every: int = 2) -> dict:
    """The whole table, or (`presets`: scene names, comma-separated) those presets' flights alone,
    every `every`-th frame streamed (the campus's 1 Hz rows aside)."""
    import time

    from aerotraj.errors import require
    from aerotraj.recon.metrics import boundary_scores
    from aerotraj.recon.pipeline import recon_cloud
    from aerotraj.world.presets import SCENE_PRESETS

    names = [n.strip() for n in presets.split(",") if n.strip()]
    for n in names:
        require(n in SCENE_PRESETS, "presets", n, f"not a scene preset; known: {', '.join(SCENE_PRESETS)}")
    require(every >= 1, "every", every, "must be >= 1")
    if names:
        return {"goal": GOAL, **_flights(names, every)}
    truth = example_buildings()
    cloud = synthetic_cloud(truth, example_trees())
    t0 = time.process_time()
    res = recon_cloud(cloud)
    cpu = time.process_time() - t0
    scores = boundary_scores([b.polygon for b in res.buildings], [b.polygon for b in truth])
    out = {
        "goal": GOAL,
        "paper": PAPER,
        "synthetic_campus": {
            "buildings_true": len(truth),
            "buildings_found": len(res.buildings),
            "trees": len(example_trees()),
            **{k: round(v, 3) for k, v in scores.items()},
            "per_building": match(res.buildings, truth),
            "tiles": res.frames,
            "ms_per_tile": round(res.ms_per_frame, 1),
            "cpu_s": round(cpu, 2),
        },
    }
    out.update(_flights(FLIGHT_PRESETS, every))
    return out


def recon_flights(scene, configs: dict, lidar: str = DEFAULT_LIDAR, seed: int = 0, every: int = 1, profile: str | None = None):
    """Plan the paper's recon flight over `scene` (60 m above the roofs, 4 m/s, perpendicular),
    simulate it frame by frame from take-off and stream every `every`-th frame (with the IMU
    samples since the last one; through `encode(frame, profile)` / `decode` when a compression
    profile is given) to one pipeline per config; rooftops come from the recon lines' frames.
    Returns ({name: ReconResult}, plan)."""
    from aerotraj.lidar import preset
    from aerotraj.plan.recon import plan_recon
    from aerotraj.recon.pipeline import ReconPipeline
    from aerotraj.sim.flight import fly

    spec = preset(lidar)
    ground = float(scene.origin[2])
    top = max(b.top for b in scene.buildings)
    plan = plan_recon(scene.buildings, spec, nominal_roof_height=top - ground, origin=scene.origin, ground=ground)
    flight = fly(scene, plan, spec, seed)
    pipes = {name: ReconPipeline(cfg, scene.frame) for name, cfg in configs.items()}
    legs = {k for k, s in enumerate(plan.segments) if s.surface == "recon"}
    last = max(k for k in range(len(flight)) if int(flight.motion.leg[flight.motion.index(flight.frame_times[k])]) in legs)
    for _, frame in flight.strided(every, stop=last + 1):  # only the streamed frames are ray cast
        if profile is not None:
            from aerotraj.compress import decode, encode

            d = decode(encode(frame, profile))
            frame.points, frame.ring, frame.column, frame.intensity = d.points, d.ring, d.column, d.intensity
        for pipe in pipes.values():
            pipe.feed(frame, frame.leg in legs)
    return {name: pipe.result() for name, pipe in pipes.items()}, plan


def score(result, truth) -> dict:
    """Boundary scores over all buildings, per-building matches, and what was missed or invented."""
    from aerotraj.recon.metrics import boundary_scores

    per = match(result.buildings, truth)
    s = boundary_scores([b.polygon for b in result.buildings], [b.polygon for b in truth])
    phantom = sum(1 for f in result.buildings if all(f.polygon.intersection(t.polygon).area <= 0 for t in truth))
    return {
        "found": f"{sum(m['found'] for m in per)}/{len(per)}",
        "phantom": phantom,
        **{k: round(v, 3) for k, v in s.items()},
        "ms_per_frame": round(result.ms_per_frame, 1),
        "odometry_ms_per_frame": round(result.odometry_ms_per_frame, 1),
        "gps_minus_odometry_m": result.gps_minus_odometry_m,
        "frames": result.frames,
        "buildings": [_named(t, result.buildings) for t in truth],
        "per_building": per,
    }


def _named(t, found) -> dict:
    """A true building beside the found one overlapping it most (intersection over union): their
    parts and the parts' roof shapes, lowest part first."""
    best = max(found, key=lambda f: f.polygon.intersection(t.polygon).area / f.polygon.union(t.polygon).area, default=None)
    if best is None or best.polygon.intersection(t.polygon).area <= 0:
        return {"name": t.name, "found": False, "parts_true": len(t.parts)}
    shapes = lambda b: [p.roof_shape for p in sorted(b.parts, key=lambda p: p.base)]  # noqa: E731
    return {"name": t.name, "found": True, "parts": f"{len(best.parts)}/{len(t.parts)}", "roof_shapes": shapes(best),
            "true_shapes": shapes(t), "named_right": shapes(best) == shapes(t)}


def _flights(names, every: int) -> dict:
    """Simulated recon flights over the preset scenes `names` (trees beside the buildings), each
    streamed once to three pipelines: frames placed by odometry from the take-off pad (default),
    by GPS, and by the true pose (the share of the error that positioning causes); the campus also
    at 1 Hz and at 1 Hz through the `high` compression profile."""
    from aerotraj.recon.pipeline import POSITIONS, ReconConfig
    from aerotraj.world.presets import scene_preset

    configs = {p: ReconConfig(position=p) for p in POSITIONS}
    out = {}
    # At 5 Hz by default (every other frame) to keep the benchmark to minutes.
    for name in names:
        sc = scene_preset(name)
        if name != "campus":
            out[name] = {k: score(r, sc.buildings) for k, r in recon_flights(sc, configs, every=every)[0].items()}
            continue
        for label, stride, profile in ((f"{10 / every:g}hz", every, None), ("1hz", 10, None), ("1hz_high", 10, "high")):
            for k, r in recon_flights(sc, configs, every=stride, profile=profile)[0].items():
                out.setdefault("campus", {})[f"{k}_{label}"] = score(r, sc.buildings)
    ms = [v["ms_per_frame"] for runs in out.values() for v in runs.values()]
    odo = [v["odometry_ms_per_frame"] for runs in out.values() for k, v in runs.items() if k.startswith("odometry")]
    summary = {p: {m: float(np.median([v[m] for runs in out.values() for k, v in runs.items() if k.split("_")[0] == p]))
                   for m in ("accuracy", "completeness")} for p in POSITIONS}
    return {"flights": out, "median_over_flights": summary, "ms_per_frame_median": float(np.median(ms)),
            "odometry_ms_per_frame_median": float(np.median(odo))}
