"""`aerotraj info BAG`: what a recorded flight holds (topics, rates, duration, GPS quality, gaps)."""

from __future__ import annotations

from pathlib import Path

import typer

from aerotraj.commands import friendly_errors


def _fmt(x, spec: str = ".3f", none: str = "-") -> str:
    return none if x is None else format(x, spec)


def _print(info) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console()
    console.print(f"[bold]{info.path}[/bold]  format {info.format}, {info.duration:.1f} s"
                  + (f" (log time {info.start:.3f} .. {info.end:.3f} s)" if info.start is not None else ""))
    table = Table()
    table.add_column("topic", no_wrap=True)  # names are what the user types back in --lidar-topic
    for name in ("type", "messages", "rate (Hz)", "role"):
        table.add_column(name)
    roles = {info.lidar_topic: "LiDAR", info.gps_topic: "GPS", info.imu_topic: "IMU"}
    for t in info.topics:
        table.add_row(t.name, t.type, str(t.count), _fmt(t.rate_hz, ".2f"), roles.get(t.name, ""))
    console.print(table)
    if info.cloud:
        c = info.cloud
        shape = f"organised {c['height']} x {c['width']}" if c["organised"] else f"unorganised, {c['width']} points"
        console.print(f"LiDAR clouds: {c['layout']} layout, {shape}; fields {', '.join(c['fields']) or 'none'}"
                      + (f"; not used: {', '.join(c['unknown_fields'])}" if c["unknown_fields"] else ""))
    if info.gps:
        g = info.gps
        console.print(f"GPS: {g['fixes']} fixes, {100 * g['fraction_with_fix']:.1f} % with a fix, "
                      f"covariance {', '.join(g['covariance_types'])}, mean 1-sigma horizontal {_fmt(g['mean_std_h'], '.2f')} m, "
                      f"vertical {_fmt(g['mean_std_v'], '.2f')} m")
    if info.mount is not None:
        console.print(f"mount (base <- LiDAR) translation {[round(v[3], 3) for v in info.mount[:3]]} m")
    for text in info.missing:
        console.print(f"[yellow]missing[/yellow] {text}")
    for text in info.warnings:
        console.print(f"[yellow]warning[/yellow] {text}")


def register(app: typer.Typer) -> None:
    @app.command()
    @friendly_errors
    def info(
        bag: Path = typer.Argument(..., help="ROS 1 .bag, ROS 2 .db3 / .mcap file or rosbag2 folder"),
        as_json: bool = typer.Option(False, "--json", help="print the summary as JSON"),
        lidar_topic: str = typer.Option(None, "--lidar-topic", help="PointCloud2 topic (default: the busiest)"),
        gps_topic: str = typer.Option(None, "--gps-topic", help="NavSatFix topic (default: the busiest)"),
        imu_topic: str = typer.Option(None, "--imu-topic", help="Imu topic (default: the busiest)"),
        base_frame: str = typer.Option("base_link", "--base-frame", help="tf frame of the drone body"),
    ):
        """List what a recorded flight holds: topics, rates, duration, GPS fix quality, what is missing."""
        import json
        import logging

        from aerotraj.ingest import inspect_bag

        logging.getLogger("aerotraj.ingest").setLevel(logging.ERROR)  # the summary lists the warnings
        result = inspect_bag(bag, lidar_topic, gps_topic, imu_topic, base_frame)
        if as_json:
            typer.echo(json.dumps(result.to_dict(), indent=2))
        else:
            _print(result)
