"""`aerotraj recon FLIGHT.mcap --out DIR`: buildings (GeoJSON with OSM tags, and CityJSON 2.0 LOD1/LOD2)
and a picture from a recon flight.

The buildings are georeferenced in the flight's own mission frame: the origin its recording names,
or else the take-off pad's first valid GPS fix.
"""

from __future__ import annotations

from pathlib import Path

from typing import Annotated

import typer

from aerotraj.commands import friendly_errors


@friendly_errors
def recon(
    flight: Annotated[Path, typer.Argument(help="recorded flight (.mcap, as `aerotraj simulate` writes)")],
    out: Annotated[Path, typer.Option("--out", help="output folder: buildings.geojson, buildings.city.json (CityJSON 2.0, LOD1 and LOD2), recon.png")],
    every: Annotated[int, typer.Option("--every", help="keep every N-th frame (10 -> 1 Hz at 10 Hz)")] = 1,
    truth: Annotated[str, typer.Option("--truth", help="ground truth for the picture and scores: a GeoJSON file or a scene preset name")] = "",
    position: Annotated[str, typer.Option("--position", help="'odometry' (LiDAR odometry from the take-off pose), 'gps' (less the bias seen on the take-off pad), or 'true' (simulation truth)")] = "odometry",
):
    """Discover buildings and their rooftop geometry from a recon flight."""
    import json

    import numpy as np

    from aerotraj.errors import require
    from aerotraj.model.cityjson import write_cityjson
    from aerotraj.model.lod2 import lod2_models
    from aerotraj.recon.pipeline import ReconConfig, ReconPipeline, plot, subsample, write_geojson
    from aerotraj.sim.recording import read_frames, read_metadata

    require(every >= 1, "every", every, "must be >= 1")
    meta = read_metadata(str(flight))
    origin = _mission_frame(flight, meta)
    recon_legs = None
    if "plan" in meta:
        segs = meta["plan"].get("segments", [])
        recon_legs = {k for k, s in enumerate(segs) if s.get("surface") == "recon"} or None
    pipe = ReconPipeline(ReconConfig(position=position), origin)
    shown = []
    # Every frame goes to the pipeline (odometry needs take-off and turns); rooftops come from
    # the recon lines' frames.
    for frame in subsample(read_frames(str(flight)), every):
        s = pipe.feed(frame, recon_legs is None or frame.leg in recon_legs)
        if s is not None and pipe.frames % 10 == 1:
            shown.append(s.points)
    result = pipe.result()
    gt = _truth(truth, origin) if truth else None
    out.mkdir(parents=True, exist_ok=True)
    write_geojson(result, out / "buildings.geojson", origin)
    # A tiered roof's building of parts: a Building whose BuildingParts each have their LOD2 solid.
    write_cityjson(out / "buildings.city.json", [m for b, e in zip(result.buildings, result.roofs)
                                                 for m in lod2_models(b, {"source": "recon", "reconRoofPlanes": len(e.planes)})], origin)
    pts = np.vstack(shown) if shown else None
    plot(result, out / "recon.png", pts, gt)
    odo = f", odometry {result.odometry_ms_per_frame:.1f} ms per frame" if position == "odometry" else ""
    typer.echo(result.message + f"; rooftops {result.ms_per_frame:.1f} ms per frame{odo}")
    if gt:
        from aerotraj.eval.bench_recon import score

        s = score(result, gt)
        typer.echo(json.dumps({k: v for k, v in s.items() if k != "per_building"}))
    typer.echo(f"wrote {out / 'buildings.geojson'}, {out / 'buildings.city.json'} and {out / 'recon.png'}")


def _mission_frame(flight: Path, meta: dict):
    """The recording's origin, or the first valid GPS fix (the take-off pad) when it names none."""
    from aerotraj.errors import InputError
    from aerotraj.geo import LocalFrame
    from aerotraj.sim.recording import read_frames

    o = meta.get("origin")
    if o:
        try:
            return LocalFrame(float(o["lat"]), float(o["lon"]), float(o["alt"]))
        except (KeyError, TypeError, ValueError):
            raise InputError("metadata.origin", o, "must be {lat, lon, alt} in WGS84 degrees / metres") from None
    fix = next((f.gps for f in read_frames(str(flight)) if f.gps is not None and f.gps.valid), None)
    if fix is None:
        raise InputError("flight", str(flight), "names no origin and has no valid GPS fix: its buildings cannot be placed on Earth")
    return LocalFrame(fix.lat, fix.lon, fix.alt)


def _truth(spec: str, origin):
    from aerotraj.world.building import load_buildings

    if Path(spec).is_file():
        return load_buildings(spec, origin)
    from aerotraj.world.presets import scene_preset

    return scene_preset(spec).buildings


def register(app: typer.Typer) -> None:
    app.command()(recon)
