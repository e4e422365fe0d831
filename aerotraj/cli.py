"""The `aerotraj` command. Thin: each area registers its commands from aerotraj/commands/,
whose bodies import the heavy modules only when run, so `aerotraj --help` stays instant."""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(
    name="aerotraj",
    help="Trajectory planning and drift-corrected 3D reconstruction of buildings with a drone LiDAR (AeroTraj).",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
)



@app.callback()
def _root() -> None:
    """Plan, fly (simulated), stream, reconstruct and evaluate AeroTraj missions."""


# One module per area; each defines register(app).
_COMMAND_MODULES = ("demo", "simulate", "plan", "recon", "ingest", "cloud", "bench", "experiments", "sweep")

for _name in _COMMAND_MODULES:
    importlib.import_module(f"aerotraj.commands.{_name}").register(app)


def main() -> None:
    app()
