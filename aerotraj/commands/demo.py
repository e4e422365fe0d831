"""`aerotraj demo`: the whole mission on a built-in campus (or the user's buildings), with its report.

`--config FILE` (JSON or YAML, e.g. a run folder's config.json) gives the MissionConfig; the options
given on the command line override its values, the others keep the file's."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from aerotraj.commands import friendly_errors, given
from aerotraj.defaults import DEFAULT_DENSITY, DEFAULT_DISTANCE, DEFAULT_LIDAR, DEFAULT_PROFILE, DEFAULT_SPEED, DEFAULT_STRIDE

# demo's option -> the MissionConfig field it sets
CONFIG_OPTIONS = {"lidar": "lidar", "density": "density", "distance": "distance", "speed": "speed", "profile": "profile",
                  "stride": "frame_stride", "recon": "recon", "recalibrate": "recalibrate", "refine": "refine", "lte": "lte",
                  "seed": "seed", "workers": "workers", "rerun": "rerun", "copc": "copc", "gnss": "gnss"}


@friendly_errors
def demo(
    out: Annotated[Path, typer.Option("--out", help="run folder (report.html, model.laz, plans, report.json)")] = Path("runs/demo"),
    scene: Annotated[str, typer.Option("--scene", help="scene preset name, or a GeoJSON or .osm file of buildings (OSM tags)")] = "demo-campus",
    config: Annotated[Path | None, typer.Option("--config", help="MissionConfig file (JSON or YAML, e.g. a run's config.json); "
                                                              "options given here override its values")] = None,
    lidar: Annotated[str, typer.Option("--lidar")] = DEFAULT_LIDAR,
    density: Annotated[float, typer.Option("--density", help="target points/m² per frame")] = DEFAULT_DENSITY,
    distance: Annotated[float, typer.Option("--distance", help="m from every face")] = DEFAULT_DISTANCE,
    speed: Annotated[float, typer.Option("--speed", help="m/s during model collection")] = DEFAULT_SPEED,
    profile: Annotated[str, typer.Option("--profile", help="compression profile: lossless, low, medium, high")] = DEFAULT_PROFILE,
    stride: Annotated[int, typer.Option("--stride", help="stream every k-th LiDAR frame (compute budget; 1 = all)")] = DEFAULT_STRIDE,
    recon: Annotated[bool, typer.Option("--recon/--no-recon", help="discover the buildings with a recon flight (else use the scene's)")] = True,
    recalibrate: Annotated[bool, typer.Option("--recalibrate/--no-recalibrate")] = True,
    refine: Annotated[bool, typer.Option("--refine/--no-refine", help="refine each SLAM session's poses at its end (loop edges between keyframes)")] = True,
    lte: Annotated[bool, typer.Option("--lte", help="emulate an LTE uplink (3.8 Mbps, 50 ms)")] = False,
    seed: Annotated[int, typer.Option("--seed")] = 0,
    workers: Annotated[int, typer.Option("--workers", min=1, help="buildings reconstructed at once (Ray tasks); one drone still flies them in turn")] = 1,
    rerun: Annotated[str | None, typer.Option("--rerun", help='live view of each building\'s session: "spawn", a viewer URL, '
                                                             'or FILE.rrd (one FILE.<session>.rrd per session)')] = None,
    copc: Annotated[bool, typer.Option("--copc", help="the merged model also as COPC (model.copc.laz) for QGIS, Potree and CesiumJS")] = False,
    default_height: Annotated[float | None, typer.Option("--default-height", help="--scene FILE: m, the total height of its buildings "
                                                                            "with neither height nor building:levels (each warned of; "
                                                                            "default: such a building is an error)")] = None,
    gnss: Annotated[str, typer.Option("--gnss", help="the drone's simulated GNSS receiver: code (single-frequency, metres) or rtk (centimetres, as survey drones carry)")] = "code",
    ctx: typer.Context = None,  # set by typer: which options the command line gave (None when called from Python)
):
    """Run a whole AeroTraj mission in simulation: recon, rooftops, plans, streamed collection with
    drift detection and recalibration, the model and report.html."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from aerotraj.run import run_demo

    options = dict(lidar=lidar, density=density, distance=distance, speed=speed, profile=profile, stride=stride, recon=recon,
                   recalibrate=recalibrate, refine=refine, lte=lte, seed=seed, workers=workers, rerun=rerun,
                   copc=copc, gnss=gnss)
    cfg = demo_config(config, **given(ctx, demo, options))
    warnings: list[str] = []
    the_scene = _load_scene(scene, cfg.seed, default_height, warnings)
    _check_cloud(cfg, the_scene.frame)
    console = Console()
    for w in warnings:
        console.print(f"[yellow]warning[/]: {w}")
    console.print(f"[bold]aerotraj demo[/]: {the_scene.name}, {len(the_scene.buildings)} buildings, {cfg.lidar}, "
                  f"{cfg.density:g} points/m², {cfg.distance:g} m, {cfg.speed:g} m/s, profile {cfg.profile}, "
                  f"every {cfg.frame_stride}. frame -> {out}")
    with Progress(TextColumn("{task.description:<28}"), BarColumn(), TextColumn("{task.completed}/{task.total} frames"),
                  TimeElapsedColumn(), console=console, transient=False) as bar:
        tasks: dict[str, int] = {}

        def progress(phase: str, done: float, total: float) -> None:
            if phase not in tasks:
                tasks[phase] = bar.add_task(phase, total=total)
            bar.update(tasks[phase], completed=done, total=total)

        # Without recon the user asked to plan on the scene file's (or preset's) own buildings.
        report = run_demo(the_scene, cfg, out, progress, known_buildings=None if cfg.recon else the_scene.buildings)
    t = report["total"]
    console.print(f"accuracy {t['accuracy_m']} m, completeness {t['completeness_m']} m, flight {t['flight_time_s']} s, "
                  f"{t['recalibrations']} recalibrations, uplink {t['uplink_mbps']} Mbps; open {out / 'report.html'}")


def demo_config(config: Path | str | None = None, **options):
    """The MissionConfig a demo runs: `config`'s file (JSON or YAML; else the defaults) with
    `options` (demo's option names, e.g. stride=2: the ones given) over it, checked (LiDAR preset,
    compression profiles, the --rerun target) before anything flies."""
    from aerotraj.compress.codec import profile as check_profile
    from aerotraj.config import MissionConfig
    from aerotraj.errors import InputError
    from aerotraj.lidar import preset

    unknown = sorted(set(options) - set(CONFIG_OPTIONS))
    if unknown:
        raise InputError(unknown[0], options[unknown[0]], f"not a demo option ({', '.join(CONFIG_OPTIONS)})")
    base = MissionConfig.load(config) if config is not None else MissionConfig()
    cfg = MissionConfig.model_validate({**base.model_dump(), **{CONFIG_OPTIONS[k]: v for k, v in options.items()}})
    preset(cfg.lidar)
    check_profile(cfg.profile)
    check_profile(cfg.recon_profile)
    if cfg.rerun is not None:
        from aerotraj.viz import check_target, per_session

        cfg = cfg.model_copy(update={"rerun": per_session(check_target(cfg.rerun))})
    return cfg


def _check_cloud(cfg, frame) -> None:
    """Refuse a bad cloud section now, not after the recon flight, naming it as the file does
    (cloud.drift.rho_m; positioning where a MissionConfig field set it)."""
    from pydantic import ValidationError

    from aerotraj.errors import InputError

    try:
        cfg.pipeline_settings(frame)
    except ValidationError as exc:
        e = exc.errors(include_url=False)[0]
        field = ".".join(str(p) for p in e["loc"])
        if not e["loc"] or e["loc"][0] not in type(cfg).model_fields:
            field = f"cloud.{field}" if field else "cloud"
        raise InputError(field, e.get("input"), e["msg"]) from None


def _load_scene(scene: str, seed: int, default_height: float | None = None, warnings: list | None = None):
    """A scene preset (at its own place), or the buildings of a GeoJSON or .osm file in that file's frame."""
    from aerotraj.errors import InputError
    from aerotraj.world.presets import SCENE_PRESETS, scene_preset
    from aerotraj.world.scene import scene_from_geojson

    path = Path(scene)
    if path.suffix.lower() in (".geojson", ".json", ".osm"):
        if not path.exists():
            raise InputError("scene", scene, "file does not exist")
        return scene_from_geojson(path, seed=seed, default_height=default_height, warnings=warnings)
    if scene not in SCENE_PRESETS:
        raise InputError("scene", scene, f"neither a .geojson / .osm file nor a scene preset ({', '.join(SCENE_PRESETS)})")
    return scene_preset(scene)


def register(app: typer.Typer) -> None:
    app.command()(demo)
