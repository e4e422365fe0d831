"""`aerotraj bench NAME [--json]`: the speed and quality figures each area promises."""

from __future__ import annotations

import importlib
import json

import typer

from aerotraj.commands import friendly_errors

# Benchmark name -> "module:function"; the function takes no arguments and returns a JSON-able dict.
BENCHMARKS: dict[str, str] = {
    "compress": "aerotraj.compress.bench:run",
    "drift": "aerotraj.slam.bench_drift:run",
    "plan": "aerotraj.plan.bench:run",
    "posegraph": "aerotraj.slam.bench_posegraph:run",
    "recon": "aerotraj.recon.bench:run",
    "sim": "aerotraj.sim.bench:run",
    "service": "aerotraj.cloud.bench:run",
    "slam": "aerotraj.slam.bench_odometry:run",
    "sweep": "aerotraj.sweep:bench",
    "tsp": "aerotraj.plan.tsp:bench_tsp",
}


def register(app: typer.Typer) -> None:
    @app.command()
    @friendly_errors
    def bench(
        name: str = typer.Argument(..., help="which benchmark: " + ", ".join(sorted(BENCHMARKS)) if BENCHMARKS else "benchmark name"),
        as_json: bool = typer.Option(False, "--json", help="print the result as JSON"),
    ):
        """Run a benchmark and print its figures."""
        from aerotraj.errors import InputError

        if name not in BENCHMARKS:
            raise InputError("bench", name, f"unknown benchmark; known: {', '.join(sorted(BENCHMARKS))}")
        module, func = BENCHMARKS[name].split(":")
        result = getattr(importlib.import_module(module), func)()
        if as_json:
            typer.echo(json.dumps(result, indent=2))
        else:
            from rich.console import Console
            from rich.pretty import Pretty

            Console().print(Pretty(result))
