"""`aerotraj bench NAME [--json] [--OPTION VALUE ...]`: the speed and quality figures each area promises."""

from __future__ import annotations

import importlib
import inspect
import json
from typing import Annotated

import typer

from aerotraj.commands import friendly_errors

# Benchmark name -> "module:function"; the function returns a JSON-able dict, and its keyword
# arguments (with defaults) are the benchmark's options: `aerotraj bench service --drones 4`.
BENCHMARKS: dict[str, str] = {
    "compress": "aerotraj.eval.bench_compress:run",
    "drift": "aerotraj.eval.bench_drift:run",
    "faults": "aerotraj.eval.bench_faults:run",
    "placement": "aerotraj.eval.bench_placement:run",
    "plan": "aerotraj.eval.bench_plan:run",
    "posegraph": "aerotraj.eval.bench_posegraph:run",
    "recon": "aerotraj.eval.bench_recon:run",
    "report": "aerotraj.eval.bench_report:run",
    "sim": "aerotraj.eval.bench_sim:run",
    "service": "aerotraj.eval.bench_cloud:run",
    "slam": "aerotraj.eval.bench_odometry:run",
    "sweep": "aerotraj.eval.sweep:bench",
    "tsp": "aerotraj.eval.bench_tsp:bench_tsp",
}
_TRUE, _FALSE = ("1", "true", "yes", "on"), ("0", "false", "no", "off")


def bench_options(name: str, fn, args: list[str]) -> dict:
    """Keyword arguments for benchmark `fn` from `--option value` / `--option=value` pairs, each
    value read as the type of the option's default; an unknown option or a bad value is an
    InputError naming it and what the benchmark takes."""
    from aerotraj.errors import InputError

    params = {p.name: p for p in inspect.signature(fn).parameters.values() if p.default is not inspect.Parameter.empty}
    known = ", ".join(f"--{k.replace('_', '-')} ({type(p.default).__name__}, default {p.default})" for k, p in params.items()) or "no options"
    out, rest = {}, list(args)
    while rest:
        arg = rest.pop(0)
        key, _, value = arg[2:].partition("=") if arg.startswith("--") else (arg, "", "")
        param = params.get(key.replace("-", "_"))
        if not arg.startswith("--") or param is None:
            raise InputError(f"bench {name}", arg, f"not an option of this benchmark; it takes {known}")
        if not value:
            if not rest:
                raise InputError(f"bench {name} {arg}", None, "needs a value")
            value = rest.pop(0)
        kind = type(param.default)
        try:
            if kind is bool:
                if value.lower() not in _TRUE + _FALSE:
                    raise ValueError(value)
                out[param.name] = value.lower() in _TRUE
            else:
                out[param.name] = kind(value) if param.default is not None else value
        except ValueError:
            raise InputError(f"bench {name} {arg}", value, f"must be a {kind.__name__}") from None
    return out


@friendly_errors
def bench(
    name: Annotated[str, typer.Argument(help="which benchmark: " + ", ".join(sorted(BENCHMARKS)) if BENCHMARKS else "benchmark name")],
    as_json: Annotated[bool, typer.Option("--json", help="print the result as JSON")] = False,
    ctx: typer.Context = None,  # set by typer: the benchmark's own options (--drones 4 ...) are its extra arguments
):
    """Run a benchmark and print its figures. Options after the name go to the benchmark
    (`aerotraj bench service --drones 4`); an unknown one lists those it takes."""
    from aerotraj.errors import InputError

    if name not in BENCHMARKS:
        raise InputError("bench", name, f"unknown benchmark; known: {', '.join(sorted(BENCHMARKS))}")
    module, func = BENCHMARKS[name].split(":")
    fn = getattr(importlib.import_module(module), func)
    result = fn(**bench_options(name, fn, list(ctx.args) if ctx is not None else []))
    if as_json:
        typer.echo(json.dumps(result, indent=2))
    else:
        from rich.console import Console
        from rich.pretty import Pretty

        Console().print(Pretty(result))


def register(app: typer.Typer) -> None:
    app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})(bench)
