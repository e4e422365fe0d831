"""`aerotraj serve` (the cloud service, or `--add-drone` to register one) and `aerotraj fly`
(a simulated flight, or a replayed recording: aerotraj's flight.mcap or any ROS 1 / ROS 2 bag,
streamed to it, obeying its commands)."""

from __future__ import annotations

import json
import logging
from pathlib import Path

from typing import Annotated

import typer

from aerotraj.commands import friendly_errors, parse_origin
from aerotraj.defaults import DEFAULT_LIDAR, DEFAULT_PROFILE


def _ssl_server(cert: Path | None, key: Path | None):
    from aerotraj.errors import InputError

    if (cert is None) != (key is None):
        raise InputError("tls-cert" if cert is None else "tls-key", None, "give both --tls-cert and --tls-key")
    if cert is None:
        return None
    import ssl

    for name, path in (("tls-cert", cert), ("tls-key", key)):
        if not path.is_file():
            raise InputError(name, str(path), "file does not exist")
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
    try:
        ctx.load_cert_chain(cert, key)
    except ssl.SSLError as exc:
        raise InputError("tls-cert", str(cert), f"not a usable certificate/key pair ({exc.reason})") from None
    return ctx


def _ssl_client(url: str, ca: Path | None):
    from aerotraj.errors import InputError

    if not url.startswith("wss://"):
        if ca is not None:
            raise InputError("tls-ca", str(ca), "only with a wss:// server URL")
        return None
    import ssl

    if ca is not None and not ca.is_file():
        raise InputError("tls-ca", str(ca), "file does not exist")
    return ssl.create_default_context(cafile=str(ca) if ca else None)


def _own_recording(path: Path) -> bool:
    """Whether `path` is aerotraj's own flight.mcap (its reader restores the exact mount and the
    simulator's take-off pose); anything else is read as a ROS bag."""
    if path.suffix != ".mcap" or not path.is_file():
        return False
    from mcap.reader import make_reader

    try:
        with path.open("rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # noqa: BLE001 - an unreadable summary: the bag reader salvages what it can
        return False
    return summary is not None and any(c.topic == "/aerotraj/frame" for c in summary.channels.values())


def _frames(scene: str | None, plan: Path | None, replay: Path | None, lidar: str | None, duration: float | None,
            origin: list[float] | None = None):
    """(frames, mission settings for the session or None, problems): `frames()` gives the frame
    iterator and the frame count (or None). The inputs are checked here; a simulated flight is
    simulated in `frames()`, once the service has accepted the session (a refused one costs nothing)."""
    from aerotraj.errors import InputError

    if (scene is None) == (replay is None):
        raise InputError("scene", scene, "give exactly one of --scene or --replay")
    if replay is not None and plan is not None:
        raise InputError("plan", str(plan), "only with --scene (a replay flies what was recorded)")
    if replay is not None:
        if not replay.exists():
            raise InputError("replay", str(replay), "does not exist")
        if _own_recording(replay):
            from aerotraj.sim.recording import read_frames

            return lambda: (read_frames(replay), None), None, []
        from aerotraj.ingest.process import bag_frames, mission_settings, resolve_origin, survey
        from aerotraj.ingest.rosbag import Problems

        problems = Problems()
        total, fix = survey(replay, problems=problems)
        settings = mission_settings(resolve_origin(origin, fix, problems))
        return lambda: (bag_frames(replay, lidar=lidar, problems=problems), total), settings, problems
    from aerotraj.lidar import preset
    from aerotraj.plan.flightplan import FlightPlan
    from aerotraj.sim.flight import SimConfig, fly, standin_plan
    from aerotraj.world.presets import scene_preset

    world = scene_preset(scene)
    flight_plan = FlightPlan.load(plan) if plan else standin_plan(world)
    if duration is not None and not duration > 0:
        raise InputError("duration", duration, "must be > 0 s")
    spec = preset(lidar or DEFAULT_LIDAR)

    def simulated():
        flight = fly(world, flight_plan, spec, config=SimConfig(duration=duration))
        return flight.frames(), len(flight)

    return simulated, None, []


@friendly_errors
def serve(
    host: Annotated[str, typer.Option("--host")] = "127.0.0.1",
    port: Annotated[int, typer.Option("--port", min=0, max=65535)] = 8765,
    data: Annotated[Path, typer.Option("--data", help="folder: drones.json (hashed tokens), sessions/")] = Path("aerotraj-data"),
    tls_cert: Annotated[Path | None, typer.Option("--tls-cert", help="PEM certificate: serve wss://")] = None,
    tls_key: Annotated[Path | None, typer.Option("--tls-key", help="PEM private key of --tls-cert")] = None,
    add_drone: Annotated[str | None, typer.Option("--add-drone", help="register (or re-key) this drone, print its token once, and exit")] = None,
    remove_drone: Annotated[str | None, typer.Option("--remove-drone", help="unregister this drone (a running service refuses it at once) and exit")] = None,
    max_message_kib: Annotated[int, typer.Option("--max-message-kib", min=1, help="largest message accepted")] = 4096,
    rerun: Annotated[str | None, typer.Option("--rerun", help='live view of every session: "spawn", a viewer URL, or FILE.rrd '
                                                        '(one FILE.<session>.rrd per session)')] = None,
):
    """Run the cloud reconstruction service until Ctrl-C (or register / unregister a drone with
    --add-drone / --remove-drone; a running service picks the change up without a restart)."""
    import asyncio
    import logging

    from aerotraj.cloud.auth import DroneRegistry
    from aerotraj.errors import InputError

    if add_drone is not None and remove_drone is not None:
        raise InputError("remove-drone", remove_drone, "give --add-drone or --remove-drone, not both")
    if remove_drone is not None:
        DroneRegistry(data / "drones.json").remove(remove_drone)
        typer.echo(f"drone {remove_drone} removed")
        return
    if add_drone is not None:
        token = DroneRegistry(data / "drones.json").add(add_drone)
        typer.echo(f"drone {add_drone} registered; its token (shown only now, stored hashed):")
        typer.echo(token)
        return
    ssl_ctx = _ssl_server(tls_cert, tls_key)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from aerotraj.cloud.server import CloudService, ServiceConfig

    pipeline_config = {}
    if rerun is not None:  # checked here: a bad value fails now, not in each session's worker
        from aerotraj.viz import check_target, per_session

        pipeline_config["rerun"] = per_session(check_target(rerun))

    async def main() -> None:
        import signal

        stop = asyncio.Event()
        for sig in (signal.SIGINT, signal.SIGTERM):  # stop cleanly: close sessions, finish the logs
            asyncio.get_running_loop().add_signal_handler(sig, stop.set)
        service = CloudService(data, ServiceConfig(max_message_bytes=max_message_kib << 10, pipeline_config=pipeline_config))
        bound = await service.start(host, port, ssl=ssl_ctx)
        logging.getLogger("aerotraj.cloud").info("serving %s://%s:%d, data in %s", "wss" if ssl_ctx else "ws", host, bound, data)
        try:
            await stop.wait()
        finally:
            await service.stop()

    asyncio.run(main())
    typer.echo("stopped")


@friendly_errors
def fly(
    server: Annotated[str, typer.Option("--server", help="ws://HOST:PORT or wss://HOST:PORT")],
    drone: Annotated[str, typer.Option("--drone")],
    token_file: Annotated[Path, typer.Option("--token-file", help="file holding the drone's token")],
    session: Annotated[str, typer.Option("--session")],
    scene: Annotated[str | None, typer.Option("--scene", help="scene preset to fly (simulated)")] = None,
    plan: Annotated[Path | None, typer.Option("--plan", help="FlightPlan JSON (default: a stand-in loop)")] = None,
    replay: Annotated[Path | None, typer.Option("--replay", help="stream this recording instead: flight.mcap, a ROS 1 .bag, a ROS 2 .db3/.mcap bag")] = None,
    profile: Annotated[str, typer.Option("--profile", help="compression profile: lossless, low, medium, high")] = DEFAULT_PROFILE,
    lte: Annotated[bool, typer.Option("--lte", help="emulate an LTE uplink (3.8 Mbps, 50 ms)")] = False,
    lidar: Annotated[str | None, typer.Option("--lidar", help=f"LiDAR preset (simulated: default {DEFAULT_LIDAR}; replay: the bag's, for the range-image codec)")] = None,
    duration: Annotated[float | None, typer.Option("--duration", help="s, stop the simulated flight early")] = None,
    realtime: Annotated[bool, typer.Option("--realtime/--as-fast-as-possible", help="pace frames at the LiDAR's rate")] = True,
    tls_ca: Annotated[Path | None, typer.Option("--tls-ca", help="CA/self-signed certificate to trust for wss://")] = None,
    origin: Annotated[str | None, typer.Option("--origin", help="replay: LAT,LON,ALT of the mission frame (default: the bag's first GPS fix)")] = None,
    keep_up: Annotated[bool, typer.Option("--keep-up/--every-frame", help="skip frames while the service says it is behind "
                                          "(at the rate it says it sustains), or send every frame however far behind it falls")] = True,
):
    """Fly (or replay), compress and stream each frame to the service; print its commands and summary.

    The progress shows the service's lag (its oldest unprocessed frame's wait, how many wait) and
    the frames skipped to keep up. A return_to_origin command ends the simulated flight there: the
    frames flown so far are streamed and the session finished (re-planning is the mission's job)."""
    from rich.console import Console

    from aerotraj.cloud.client import ClientError, DroneClient
    from aerotraj.cloud.netem import LTE
    from aerotraj.compress.codec import profile as check_profile
    from aerotraj.errors import InputError

    check_profile(profile)
    if not token_file.is_file():
        raise InputError("token-file", str(token_file), "file does not exist")
    if not server.startswith(("ws://", "wss://")):
        raise InputError("server", server, "must start with ws:// or wss://")
    token = token_file.read_text().strip()
    ssl_ctx = _ssl_client(server, tls_ca)
    logging.getLogger("aerotraj.ingest").setLevel(logging.ERROR)  # a bag's problems are listed once, below
    make_frames, mission, problems = _frames(scene, plan, replay, lidar, duration, parse_origin(origin))
    console = Console(stderr=True)  # progress and commands; stdout holds only the summary JSON
    client = DroneClient(server, drone, token, session, ssl=ssl_ctx, link=LTE if lte else None, mission=mission).start()
    try:
        if not client.wait_connected(60):
            raise InputError("server", server, client.failure or client.waiting or "no answer within 60 s")
        frames, total = make_frames()
        last_seq, skipped = _stream_with_progress(client, frames, total, profile, realtime, keep_up, console)
        if last_seq < 0:
            raise InputError("replay" if replay else "scene", str(replay or scene), "the flight has no frames")
        console.print(f"flight over after frame {last_seq}; waiting for the model...")
        try:
            summary = client.finish(last_seq)
        except ClientError as exc:
            raise InputError("server", server, str(exc)) from None
        for cmd in client.poll_commands():
            console.print(_command_line(cmd))
    finally:
        client.close()
    for text in problems:
        console.print(f"[yellow]warning[/yellow] {text}")
    typer.echo(json.dumps(_printed(summary, client, skipped), indent=2, default=str))


def _printed(summary: dict, client, skipped: int) -> dict:
    """The summary `fly` prints: without the per-frame lists (the means and p99s say it), with the drone side's counts."""
    s = client.stats
    return {**{k: v for k, v in summary.items() if k not in ("latency_samples_ms", "lag_samples")},
            "client": {"sent": s.sent, "acked": s.acked, "dropped": s.dropped, "reconnects": s.reconnects, "bytes_sent": s.bytes_sent,
                       "skipped_to_keep_up": skipped, "deferred_by_service": s.deferred}}


def _command_line(cmd: dict) -> str:
    return f"[yellow]command[/] {cmd.get('cmd')} at frame {cmd.get('seq')}: {cmd.get('reason', '')}"


def _lag_text(lag) -> str:
    if lag is None:
        return "cloud lag ?"
    return f"cloud lag {lag.age_s:.1f} s ({lag.frames} frames{', behind' if lag.behind else ''})"


def _stream_with_progress(client, frames, total, profile: str, realtime: bool, keep_up: bool, console) -> tuple[int, int]:
    """Stream the flight (aerotraj.drone.Streamer) with a progress bar and the cloud's commands
    printed as they come; a return_to_origin ends it. The last frame's seq (-1: none) and the
    frames skipped to keep up."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn

    from aerotraj.drone import Streamer

    streamer = Streamer(client, profile, realtime=realtime, keep_up=keep_up)
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[info]}"), console=console) as bar:
        task = bar.add_task("streaming", total=total, info="")

        def shown(frame) -> None:
            s = client.stats
            bar.update(task, advance=1, info=f"acked {s.acked}, queued {client.backlog}, dropped {s.dropped}, "
                                             f"{_lag_text(client.lag)}, skipped {streamer.skipped}")

        streamed = streamer.stream(((f, 0) for f in frames), stop_on_return=True, on_command=lambda cmd: bar.console.print(_command_line(cmd)),
                                   on_frame=shown)
        if streamed.command is not None:
            bar.console.print("[yellow]returning to origin: flight ends here[/]")
    if streamer.skipped:
        bar.console.print(f"[yellow]skipped {streamer.skipped} frames to keep up with the service[/]")
    return streamer.last_seq, streamer.skipped


def register(app: typer.Typer) -> None:
    app.command()(serve)
    app.command()(fly)
