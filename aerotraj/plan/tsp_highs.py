"""HiGHS instances for the exact TSP solvers (aerotraj.plan.tsp_dfj, aerotraj.plan.tsp_mtz)."""

from __future__ import annotations


def new_highs():
    """A Highs instance; the first one in a process prints a banner on the C stdout, which would
    corrupt `bench --json` output, so fd 1 points at /dev/null while it is made."""
    import os
    import sys

    import highspy

    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            h = highspy.Highs()
    finally:
        os.dup2(saved, 1)
        os.close(saved)
    h.setOptionValue("output_flag", False)
    return h


def configured_highs(mip_nodes: int, seed: int):
    """A silent Highs instance that stops on work only: at most `mip_nodes` branch-and-bound nodes, one
    thread, the seed fixed, no time limit (HiGHS's search is then repeatable whatever the load), and
    an exact optimality gap."""
    h = new_highs()
    # Prove optimality exactly: the default relative gap (1e-4) would accept a tour 10 units too long on pr76.
    options = {"threads": 1, "random_seed": int(seed), "mip_max_nodes": int(mip_nodes), "mip_rel_gap": 0.0, "mip_abs_gap": 1e-6}
    for name, value in options.items():
        set_option(h, name, value)
    return h


def set_option(h, name: str, value) -> None:
    """Set a HiGHS option, or raise: a misspelt or renamed option must not be ignored silently."""
    import highspy

    if h.setOptionValue(name, value) != highspy.HighsStatus.kOk:
        raise RuntimeError(f"HiGHS {highs_version()} refused option {name} = {value!r}")


def highs_version() -> str:
    h = new_highs()
    return f"{h.versionMajor()}.{h.versionMinor()}.{h.versionPatch()}"
