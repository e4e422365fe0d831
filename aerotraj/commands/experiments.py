"""`aerotraj experiments`: the paper's evaluation tables in simulation (aerotraj.eval.experiments)."""

from __future__ import annotations

import os
from pathlib import Path

from typing import Annotated

import typer

from aerotraj.commands import friendly_errors


@friendly_errors
def experiments(
    out: Annotated[Path, typer.Option("--out", help="folder for experiments.md, results.json and the saved cases")] = Path("runs/experiments"),
    quick: Annotated[bool, typer.Option("--quick", help="the reduced set: 0.4x buildings, fewer cases, the baselines on the first 60 s (about 30 minutes on 2 cores)")] = False,
    only: Annotated[list[str] | None, typer.Option("--only", help="tables to run, by name (repeat or comma-separate): buildings, recalibration, "
                                       "baselines, planner, compression, speed, sweeps, density, distance, orientation; shapes and hard only when named")] = None,
):
    """Reproduce the paper's evaluation in simulation: markdown tables with the paper's numbers
    beside ours and a verdict per table. Resumable: finished cases are saved and skipped on rerun."""
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")  # two shared cores: one thread per process
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from aerotraj.eval.experiments import plan_tables, run_experiments, select

    select(plan_tables(quick), only)  # refuse unknown names before anything is written
    console = Console()
    with Progress(TextColumn("{task.description:<44}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console) as bar:
        cases = bar.add_task("cases", total=None)
        frames = bar.add_task("", total=None, visible=False)

        def on_case(i: int, n: int, case, result) -> None:
            bar.update(cases, total=n, completed=i + (result is not None))
            if result is None:
                bar.reset(frames, total=None, description=case.key[:44], visible=True)
            else:
                figures = ", ".join(f"{k} {result[k]}" for k in ("accuracy_m", "completeness_m", "slam_error_m", "flight_time_s")
                                    if result.get(k) is not None)
                console.print(f"{case.key}: {figures or result.get('skipped', '')} ({result['wall_s']} s)")

        def progress(phase: str, done: float, total: float) -> None:
            bar.update(frames, completed=done, total=total)

        doc = run_experiments(out, quick=quick, only=only, on_case=on_case, progress=progress)
    for t in doc["tables"]:
        console.print(f"[bold]{t['name']}[/]: {t['verdict']}")
    console.print(f"tables: {out / 'experiments.md'}, numbers: {out / 'results.json'}")


def register(app: typer.Typer) -> None:
    app.command()(experiments)
