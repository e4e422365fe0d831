"""`aerotraj plan` (model collection around one building) and `aerotraj plan-recon` (lawnmower over an area).

Each writes a run folder: plan.json (FlightPlan.save, what `aerotraj simulate --plan` flies), the
autopilot/GIS exports (the LiDAR mount set at each tour boundary by the `--mount` command, see
aerotraj.plan.mount), config.json (with the mission frame and the mount) and plan.png. A GeoJSON
or .osm input is planned in its own frame at its centroid, so the exports lie where the building is;
a preset lives at the presets' origin. A file of several buildings (or several `--id`) plans each
into its own subfolder (named by its OSM id, else its name) and writes summary.json beside them;
an outline's building:parts are one building (`aerotraj.world.parts`), planned as one flight that
covers every part's exposed faces and keeps the stand-off from all of them (`--each-part`: a flight
per part). Each building of a file is planned among the file's other buildings
(`aerotraj.world.neighbours`): its flight keeps the stand-off from theirs too, and the faces they
cover (a shared wall) are not scanned; each flight's clearance from the others is in the summary,
with a warning where it is below the stand-off less the margin. Every plan reports its clearance
and the planner's coverage check (`aerotraj.plan.verify`: the cells below the density and, of
them, those out of reach at the stand-off), a building of parts per part.
"""

from __future__ import annotations

import json
from pathlib import Path

from typing import Annotated

import typer

from aerotraj.commands import friendly_errors
from aerotraj.defaults import DEFAULT_DENSITY, DEFAULT_LIDAR, PLAN_MARGIN

PROGRESS_CELLS = 200  # a tour with more cells may take a while to route: `plan` says so before it starts


def _is_file(spec: str) -> bool:
    return spec.lower().endswith((".geojson", ".json", ".osm")) or Path(spec).is_file()


def _buildings(spec: str, ids: list[str] | None, each_part: bool = False, default_height: float | None = None):
    """(buildings, frame, warnings): a preset at the presets' origin, or a GeoJSON / .osm file's
    buildings (those `ids` name, else all; `each_part`: an outline's parts each a building; those
    without height or levels at `default_height`) in the file's frame."""
    from aerotraj.errors import require

    if _is_file(spec):
        from aerotraj.world.building import read_buildings

        got = read_buildings(spec, select=ids or None, each_part=each_part, default_height=default_height)
        return got.buildings, got.frame, got.warnings
    require(not ids, "id", ids, "selects buildings of a GeoJSON or .osm file; a preset is one building")
    from aerotraj.geo import DEFAULT_ORIGIN
    from aerotraj.world.presets import building_preset

    return [building_preset(spec)], DEFAULT_ORIGIN, []


def _folders(buildings) -> list[str]:
    """One subfolder name per building: its OSM id (way-123), else its name, made unique."""
    import re

    names, seen = [], {}
    for b in buildings:
        base = re.sub(r"[^a-z0-9]+", "-", (b.osm_id or b.name).lower()).strip("-") or "building"
        seen[base] = seen.get(base, 0) + 1
        names.append(base if seen[base] == 1 else f"{base}-{seen[base]}")
    return names


def _clearance_from_others(plan, building, others, distance: float) -> tuple[float, str]:
    """(metres, who): the plan's closest approach to a building other than its own (inf, "" if none
    comes within `distance` horizontally)."""
    import shapely

    from aerotraj.plan.clearance import Clearance, sample_legs

    pts = sample_legs(plan.waypoints, 0.5)
    path = shapely.LineString(plan.waypoints[:, :2]) if len(plan.waypoints) > 1 else shapely.Point(plan.waypoints[0, :2])
    best, who = float("inf"), ""
    for o in others:
        if (o.osm_id, o.name) == (building.osm_id, building.name) or shapely.distance(path, o.polygon) >= distance:
            continue
        d = float(Clearance(o).distance(pts).min())
        if d < best:
            best, who = d, o.osm_id or o.name
    return best, who


def _area(path: str):
    """(area, frame) from a GeoJSON or .osm file in its own frame: its buildings (when every feature
    has building tags, or from an .osm file) or the outer ring of its first polygon in ENU."""
    import numpy as np

    from aerotraj.errors import InputError
    from aerotraj.geo import frame_for_geojson
    from aerotraj.world.building import read_buildings, read_geojson

    if str(path).lower().endswith(".osm"):  # OSM XML: its buildings
        return read_buildings(path)
    data = read_geojson(path, "area")
    feats = data.get("features", [data])
    if isinstance(feats, list) and feats and all(isinstance(f, dict) and any(k in (f.get("properties") or {}) for k in ("height", "building", "building:levels")) for f in feats):
        return read_buildings(data)
    for k, f in enumerate(feats if isinstance(feats, list) else []):
        g = f.get("geometry") if isinstance(f, dict) else None
        if isinstance(g, dict) and g.get("type") == "Polygon" and g.get("coordinates"):
            field = f"features[{k}].geometry" if "features" in data else "feature.geometry"
            frame = frame_for_geojson(g, field)
            ll = np.array([p[:2] for p in g["coordinates"][0]], float)
            return frame.to_enu(ll[:, 1], ll[:, 0], np.full(len(ll), frame.alt0))[:, :2], frame
    raise InputError("area", path, "needs a Polygon feature (lon/lat) or building features")


@friendly_errors
def plan_cmd(
    *,
    building: Annotated[str, typer.Option("--building", help="preset name (small-rect, gabled, ...), or a GeoJSON or .osm file "
                                                             "(every building in it, each in its own subfolder)")],
    ids: Annotated[list[str] | None, typer.Option("--id", help="only this building of the file: an OSM id (way/123 or 123) or "
                                                              "its name; repeatable")] = None,
    lidar: Annotated[str, typer.Option(help="LiDAR preset")] = DEFAULT_LIDAR,
    density: Annotated[float, typer.Option(help="target points/m² per frame")] = DEFAULT_DENSITY,
    distance: Annotated[float | None, typer.Option(help="metres from each face (default: the LiDAR preset's recommended distance)")] = None,
    speed: Annotated[float | None, typer.Option(help="m/s (default: the LiDAR preset's recommended speed)")] = None,
    parallel_penalty: Annotated[float, typer.Option(help="lambda: metres per non-parallel edge")] = 5.0,
    margin: Annotated[float, typer.Option(help="clearance margin: never closer than distance - margin (waypoints pushed out of "
                                               "corners, connections between them)")] = PLAN_MARGIN,
    solver: Annotated[str, typer.Option(help="TSP method: auto, dfj, mtz, heuristic")] = "auto",
    mount: Annotated[str, typer.Option("--mount", help="how the autopilot exports turn the LiDAR between tours: gimbal-manager "
                                                       "(MAV_CMD_DO_GIMBAL_MANAGER_PITCHYAW), mount-control (MAV_CMD_DO_MOUNT_CONTROL), "
                                                       "servo (MAV_CMD_DO_SET_SERVO), manual (MAV_CMD_DO_PAUSE_CONTINUE: "
                                                       "the operator turns it)")] = "gimbal-manager",
    hover: Annotated[float | None, typer.Option(help="s hovering at each tour boundary while the mount turns "
                                                     "(default: a few seconds, a gimbal's 90° turn)")] = None,
    servo_channel: Annotated[int | None, typer.Option(help="--mount servo: the servo output (default: AUX1, servo 9)")] = None,
    servo_pwm_vertical: Annotated[int | None, typer.Option(help="--mount servo: PWM µs for the spin axis vertical (sides)")] = None,
    servo_pwm_horizontal: Annotated[int | None, typer.Option(help="--mount servo: PWM µs for the spin axis horizontal (roof)")] = None,
    each_part: Annotated[bool, typer.Option("--each-part", help="plan each building:part of an outline as a flight of its own "
                                                                "(default: the outline's parts one building, one flight)")] = False,
    default_height: Annotated[float | None, typer.Option("--default-height", help="m: the total height of the file's buildings "
                                                                            "with neither height nor building:levels (each one "
                                                                            "warned of; default: such a building is an error)")] = None,
    force: Annotated[bool, typer.Option("--force", help="plan a building past the planning-effort limits (aerotraj.limits: "
                                                        "MAX_TOUR_CELLS, MAX_FACE_CELLS): may take many minutes")] = False,
    out: Annotated[Path, typer.Option("--out", help="run folder")],
):
    """Plan the model-collection flight around a building, or around each building of a file."""
    from aerotraj.lidar import preset, recommended
    from aerotraj.plan.collection import PlannerConfig
    from aerotraj.plan.mount import MountConfig

    import open3d  # noqa: F401  the clearance's ray casting: loaded once, before the first building's planning clock starts

    targets, frame, warnings = _buildings(building, ids, each_part, default_height)
    spec = preset(lidar)
    rec = recommended(lidar)  # the preset's pre-computed parameters (aerotraj sweep --write-preset)
    distance, speed = (rec.distance if distance is None else distance), (rec.speed if speed is None else speed)
    cfg = PlannerConfig(density=density, distance=distance, speed=speed, parallel_penalty=parallel_penalty, margin=margin, solver=solver,
                        **({"max_cells": None, "max_face_cells": None} if force else {}))
    mount_options = {"hover_s": hover, "servo_channel": servo_channel, "servo_pwm_vertical": servo_pwm_vertical,
                     "servo_pwm_horizontal": servo_pwm_horizontal}
    mount_cfg = MountConfig(kind=mount, **{k: v for k, v in mount_options.items() if v is not None})
    common = {"frame": frame.to_dict(), "lidar": spec.to_dict(), "planner": cfg.to_dict(), "recommended": rec.to_dict(), "mount": mount_cfg.to_dict()}
    others = _obstacles(building, frame, targets, warnings, each_part, default_height) if _is_file(building) else []
    if others:
        from aerotraj.world.neighbours import among

        targets = [among(b, others, cfg.distance) for b in targets]
    if len(targets) == 1:
        _plan_building(targets[0], frame, spec, cfg, mount_cfg, out, {"building": building, **common}, warnings)
    else:
        _plan_each(building, targets, others, frame, spec, cfg, mount_cfg, out, common, warnings)
    for w in warnings:
        typer.echo(f"warning: {w}", err=True)


def _plan_each(building: str, targets, others, frame, spec, cfg, mount_cfg, out: Path, common: dict, warnings: list) -> None:
    """Plan each of a file's buildings into its subfolder (each one's size checked before the first
    is planned) and write summary.json with each flight's clearance from the `others`."""
    from aerotraj.plan.effort import check_effort

    for b in targets:
        check_effort(b, spec, cfg)
    rows = []
    for b, folder in zip(targets, _folders(targets)):
        run = _plan_building(b, frame, spec, cfg, mount_cfg, out / folder, {"building": building, "id": b.osm_id, "name": b.name, **common},
                             warnings)
        near, who = _clearance_from_others(run.plan, b, others, cfg.distance)
        m = run.plan.meta
        rows.append({"id": b.osm_id, "name": b.name, "folder": folder, "part_of": b.part_of, "top_m": round(b.top, 3),
                     "roof_shape": b.roof_shape, "length_m": round(m["length_m"], 1), "duration_s": round(m["duration_s"], 1),
                     "planning_s": round(m["planning_s"], 3), "min_clearance_m": round(m["min_clearance_m"], 3),
                     "nearest_other": who or None, "clearance_from_others_m": None if who == "" else round(near, 3),
                     "coverage": m["coverage"], **({"parts": m["parts"]} if "parts" in m else {})})
        if who and near < cfg.distance - cfg.margin:
            warnings.append(f"{b.osm_id or b.name}: its flight passes {near:.1f} m from {who}, inside the stand-off ({cfg.distance:g} m "
                            f"less the {cfg.margin:g} m margin): not safe to fly as planned")
    (out / "summary.json").write_text(json.dumps({"building": building, **common, "buildings": rows, "warnings": warnings}, indent=1))
    typer.echo(_summary_table(rows, out))


def _plan_building(b, frame, spec, cfg, mount, out: Path, config: dict, warnings: list):
    """Plan one building into `out` (plan.json, exports, config.json, plan.png), the size of a tour
    over PROGRESS_CELLS shown before its route is solved; returns the run. A flight above
    LEGAL_CEILING adds a warning."""
    from aerotraj.limits import LEGAL_CEILING
    from aerotraj.plan.collection import run_collection
    from aerotraj.plan.export import export_all
    from aerotraj.plan.figures import plot_collection
    from aerotraj.plan.verify import verify_plan

    def progress(surface: str, cells: int) -> None:
        if cells > PROGRESS_CELLS:
            typer.echo(f"{b.name} {surface}: {cells} cells, connecting them and solving the route", err=True)

    run = run_collection(b, spec, cfg, progress=progress)
    climb = float(run.plan.waypoints[:, 2].max() - b.base)
    if climb > LEGAL_CEILING:
        warnings.append(f"{b.osm_id or b.name}: the flight climbs to {climb:.0f} m above the building's ground, above the "
                        f"{LEGAL_CEILING:g} m ceiling of the EU open category (US Part 107: 400 ft, or 400 ft above a structure "
                        "within 400 ft of it): check the airspace rules and permits where it flies")
    out.mkdir(parents=True, exist_ok=True)
    run.plan.meta.update(verify_plan(run.plan, b, spec, cfg.density, cfg.distance, cfg.margin))
    run.plan.save(out / "plan.json")
    export_all(run.plan, out, frame, mount=mount)
    (out / "config.json").write_text(json.dumps(config, indent=1))
    plot_collection(run, b, out / "plan.png")
    m = run.plan.meta
    typer.echo(f"{b.name}: {m['length_m']:.0f} m, {m['duration_s']:.0f} s at {cfg.speed:g} m/s, "
               f"{sum(t['cells'] for t in m['tours'].values())} cells, planned in {m['planning_s']:.2f} s -> {out}")
    for row in m.get("parts", []):
        who = f"{row['name']} ({row['id']})" if row["id"] else row["name"]
        typer.echo(f"  part {who}: {row['base_m']:g}-{row['top_m']:g} m, {row['roof_shape']}, {row['faces']} faces, "
                   f"clearance {row['min_clearance_m']:.1f} m, {_covered(row, cfg.density)}")
    if m["coverage"]["below_density"]:
        warnings.append(f"{b.osm_id or b.name}: {_covered(m['coverage'], cfg.density)} (the planner's density model, the building in the way)")
    return run


def _covered(c: dict, density: float) -> str:
    """A coverage row (`aerotraj.plan.verify`) in words: every 1 m² cell at the density, or how many are not."""
    if c["below_density"] == 0:
        return f"all {c['cells']} cells at >= {density:g} points/m² in one frame"
    reach = f", {c['out_of_reach']} of them out of reach at the stand-off" if c.get("out_of_reach") else ""
    return f"{c['below_density']} of {c['cells']} cells below {density:g} points/m² (worst {c['min_density']:.2f}{reach})"


def _obstacles(spec: str, frame, targets, warnings: list, each_part: bool, default_height: float | None) -> list:
    """Every building of the file (read as the targets were): each flight's neighbours, and its
    clearance from them is measured; when some other building's tags do not read (an --id run), the
    planned ones only."""
    from aerotraj.errors import InputError
    from aerotraj.world.building import read_buildings

    try:
        return read_buildings(spec, frame, each_part=each_part, default_height=default_height).buildings
    except InputError as e:
        warnings.append(f"clearance from the buildings not planned is not checked ({e})")
        return list(targets)


def _summary_table(rows: list[dict], out: Path) -> str:
    head = ("id", "name", "top m", "roof", "plan m", "flight s", "planned s", "clearance m", "from others m")
    body = [(r["id"] or "-", r["name"] + (f" (part of {r['part_of']})" if r["part_of"] else f" ({len(r['parts'])} parts)" if "parts" in r else ""), f"{r['top_m']:.1f}", r["roof_shape"],
             f"{r['length_m']:.0f}", f"{r['duration_s']:.0f}", f"{r['planning_s']:.2f}", f"{r['min_clearance_m']:.1f}",
             "-" if r["nearest_other"] is None else f"{r['clearance_from_others_m']:.1f} ({r['nearest_other']})") for r in rows]
    widths = [max(len(str(x)) for x in col) for col in zip(head, *body)]
    line = lambda cells: "  ".join(str(c).ljust(w) for c, w in zip(cells, widths)).rstrip()  # noqa: E731
    return "\n".join([f"{len(rows)} buildings -> {out} (summary.json)", line(head), *map(line, body)])


@friendly_errors
def plan_recon_cmd(
    *,
    area: Annotated[str, typer.Option("--area", help="GeoJSON: an area polygon or building footprints; or an .osm file")],
    lidar: Annotated[str, typer.Option(help="LiDAR preset")] = DEFAULT_LIDAR,
    roof_height: Annotated[float, typer.Option(help="nominal roof height (m above ground)")] = 20.0,
    altitude: Annotated[float, typer.Option(help="metres above the nominal roof")] = 60.0,
    speed: Annotated[float, typer.Option(help="m/s")] = 4.0,
    density: Annotated[float, typer.Option(help="recon points/m² per frame on the roof plane")] = 1.0,
    max_duration: Annotated[float, typer.Option(help="battery limit (s)")] = 1500.0,
    out: Annotated[Path, typer.Option("--out", help="run folder")],
):
    """Plan the recon lawnmower over an area."""
    from aerotraj.lidar import preset
    from aerotraj.plan.export import export_all
    from aerotraj.plan.figures import plot_plan
    from aerotraj.plan.recon import area_polygon, plan_recon

    a, frame = _area(area)
    spec = preset(lidar)
    plan = plan_recon(a, spec, roof_height, altitude, speed, density, max_duration)
    out.mkdir(parents=True, exist_ok=True)
    plan.save(out / "plan.json")
    export_all(plan, out, frame)
    (out / "config.json").write_text(json.dumps({"area": area, "frame": frame.to_dict(), "lidar": spec.to_dict(), "roof_height": roof_height, "altitude": altitude,
                                                 "speed": speed, "density": density, "max_duration": max_duration}, indent=1))
    buildings = a if isinstance(a, list) else []
    plot_plan(plan, out / "plan.png", buildings, area_polygon(a))
    typer.echo(f"recon: {plan.meta['lines']} lines, {plan.length:.0f} m, {plan.duration:.0f} s -> {out}")


def register(app: typer.Typer) -> None:
    app.command("plan")(plan_cmd)
    app.command("plan-recon")(plan_recon_cmd)
