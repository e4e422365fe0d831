"""The verdict per experiments table: does the paper's ordering hold in our figures, said plainly
("holds", "does not hold", and why), from the table's rows. `aerotraj.eval.experiments` builds
the tables and writes them with these verdicts beside the paper's numbers.
"""

from __future__ import annotations

HEAD_S = 60.0  # s: the piece of the flight the baselines fly, and over which every run's SLAM error is also given
HEAD_ROW = f"AeroTraj, first {HEAD_S:g} s"
NO_RECAL_ROW = "SLAM-only (our LIO, no recalibration)"
UNREFINED_ROW = "SLAM-only (our LIO, no refinement, no recalibration)"  # the odometry's online poses alone


def fmt(v) -> str:
    if v is None:
        return "—"
    if isinstance(v, float):
        return f"{v:.0f}" if abs(v) >= 100 else f"{v:.1f}" if abs(v) >= 10 else f"{v:.3f}"
    return str(v)


def qa(r: dict) -> str:
    return f"{fmt(r.get('accuracy_m'))}/{fmt(r.get('completeness_m'))} m"


def better(a: dict, b: dict, keys=("accuracy_m", "completeness_m")) -> bool:
    """a strictly better (lower) than b on every key; a missing figure counts as worse."""
    inf = float("inf")
    return all((a.get(k) if a.get(k) is not None else inf) < (b.get(k) if b.get(k) is not None else inf) for k in keys)


def verdict_buildings(res: dict[str, dict]) -> str:
    got = {k: v for k, v in res.items() if v.get("accuracy_m") is not None}
    if not got:
        return "not run yet"
    paper = [k for k, v in got.items() if v["accuracy_m"] <= 0.16 and v["completeness_m"] <= 0.09]
    goal = [k for k, v in got.items() if v["accuracy_m"] <= 0.08 and v["completeness_m"] <= 0.05]
    misses = ", ".join(f"{k} {qa(v)}" for k, v in got.items() if k not in goal)
    return (f"{len(paper)} of {len(got)} buildings within the paper's range (accuracy ≤ 0.16 m, completeness ≤ 0.09 m); "
            f"{len(goal)} of {len(got)} meet the issue's goal (≤ 0.08 / ≤ 0.05 m)" + (f"; short of the goal: {misses}" if misses else ""))


def verdict_shapes(res: dict[str, dict]) -> str:
    """Issue 23's goal georeferenced on the RTK rows ('<name> rtk'), and after the rigid fit onto the
    truth on every row (the code receiver's georeferenced figures are its take-off placement's)."""
    got = {k: v for k, v in res.items() if v.get("accuracy_m") is not None}
    if not got:
        return "not run yet"
    meets = lambda v, keys: all(v.get(k) is not None and v[k] <= goal for k, goal in zip(keys, (0.05, 0.04)))  # noqa: E731
    rtk = {k: v for k, v in got.items() if k.endswith(" rtk")}
    geo_misses = ", ".join(f"{k} {qa(v)}" for k, v in rtk.items() if not meets(v, QA))
    shape_misses = ", ".join(f"{k} {fmt(v.get(SHAPE[0]))}/{fmt(v.get(SHAPE[1]))} m" for k, v in got.items() if not meets(v, SHAPE))
    geo = (f"with RTK {sum(meets(v, QA) for v in rtk.values())} of {len(rtk)} rows meet issue 23's goal (accuracy ≤ 0.05 m, "
           f"completeness ≤ 0.04 m)" + (f" (short of it: {geo_misses})" if geo_misses else "") + "; " if rtk else "")
    return (geo + f"after the rigid fit onto the truth {sum(meets(v, SHAPE) for v in got.values())} of {len(got)} rows with either "
            f"receiver do" + (f" (short of it: {shape_misses})" if shape_misses else ""))


def verdict_receivers(res: dict[str, dict]) -> str:
    rtk = {k.rsplit(" ", 1)[0]: v for k, v in res.items() if k.endswith(" rtk") and v.get("accuracy_m") is not None}
    if not rtk:
        return "not run yet"
    goal = [k for k, v in rtk.items() if v["accuracy_m"] <= 0.06 and (v.get("shape_accuracy_m") or 1.0) <= 0.04]
    misses = ", ".join(f"{k} {qa(v)}" for k, v in rtk.items() if k not in goal)
    return (f"with RTK {len(goal)} of {len(rtk)} buildings meet issue 19's goal (georeferenced accuracy ≤ 0.06 m, shape ≤ 0.04 m)"
            + (f"; short of it: {misses}" if misses else ""))


QA = ("accuracy_m", "completeness_m")
SHAPE = ("shape_accuracy_m", "shape_completeness_m")


def pairs(res: dict[str, dict], a: str, b: str, keys=QA) -> list[tuple[str, dict, dict]]:
    """(building, result a, result b) for rows labelled '<building> <a>' and '<building> <b>', both run."""
    out = []
    for lab, r in res.items():
        if lab.endswith(f" {a}"):
            name = lab[: -len(a) - 1]
            other = res.get(f"{name} {b}", {})
            if r.get(keys[0]) is not None and other.get(keys[0]) is not None:
                out.append((name, r, other))
    return out


def figures(r: dict, keys) -> str:
    return qa(r) if tuple(keys) == QA else "/".join(fmt(r.get(k)) for k in keys) + " m"


def pair_verdict(pairs, claim: str, a: str, b: str, same_reason: str = "identical results", keys=QA) -> str:
    """'holds' when a is better than b on every key (accuracy and completeness unless told) for every
    building, else the numbers."""
    if not pairs:
        return "not run yet"
    same = [n for n, x, y in pairs if all(abs(x[k] - y[k]) < 1e-4 for k in keys)]
    fails = [f"{n}: {a} {figures(x, keys)} vs {b} {figures(y, keys)}" for n, x, y in pairs if n not in same and not better(x, y, keys)]
    what = " and ".join({"accuracy_m": "accuracy", "completeness_m": "completeness", "slam_error_head_m": f"SLAM error over the first {HEAD_S:g} s"}.get(k, k)
                        for k in keys)
    text = f"{claim} on {len(pairs) - len(same) - len(fails)} of {len(pairs)} buildings ({what})"
    if same:
        text += f"; {same_reason} on {', '.join(same)} ({figures(next(x for n, x, _ in pairs if n == same[0]), keys)})"
    return ("holds: " if not fails and not same else "does NOT hold: ") + text + ("; worse or mixed: " + "; ".join(fails) if fails else "")


def verdict_recalibration(res):
    return pair_verdict(pairs(res, "w", "w/o"), "recalibration helps", "w", "w/o",
                         "no drift exceeded the threshold, so no recalibration flew and w = w/o")


def verdict_hard(res):
    """Issue 19's goal on the hard scenes: recalibration improves accuracy by >= 30 % over the
    same flight without it (paper: 70 % on average), its flight-time cost beside the paper's 35 %."""
    got = pairs(res, "w", "w/o")
    if not got:
        return "not run yet"
    parts, ok = [], 0
    for name, w, wo in got:
        gain = 1 - w["accuracy_m"] / wo["accuracy_m"] if wo["accuracy_m"] > 0 else 0.0
        cost = (f", flight {100 * (w['flight_time_s'] / wo['flight_time_s'] - 1):+.0f} %"
                if w.get("flight_time_s") and wo.get("flight_time_s") else "")
        fired = w.get("recalibrations", 0)
        ok += gain >= 0.30
        parts.append(f"{name}: {fmt(wo['accuracy_m'])} -> {fmt(w['accuracy_m'])} m ({100 * gain:.0f} %){cost}, "
                     + (f"{fired} recalibration(s)" if fired else "recalibration did not fire"))
    return (("holds: " if ok == len(got) else "does NOT hold: ") + f"recalibration improves accuracy by >= 30 % on {ok} of {len(got)} "
            "hard scenes (paper: 70 % on average, at 35 % longer flights); " + "; ".join(parts))


def verdict_baselines(res):
    """AeroTraj against each baseline: against GPS-only and KISS-ICP over the piece they flew (its
    accuracy, completeness of what it saw and SLAM error), against our LIO without recalibration
    (and without refinement) over the whole flight."""
    head_keys = (*QA, "slam_error_head_m")
    parts = [pair_verdict(pairs(res, ours, other, keys), "AeroTraj better", ours, other,
                           "no recalibration flew, so the two are the same flight" if other == NO_RECAL_ROW else "identical results", keys)
             for ours, other, keys in ((HEAD_ROW, "GPS-only", head_keys), (HEAD_ROW, "SLAM-only (unmodified KISS-ICP)", head_keys),
                                       ("AeroTraj", NO_RECAL_ROW, QA), ("AeroTraj", UNREFINED_ROW, QA))]
    return " | ".join(f"vs {o}: {p}" for o, p in zip(("GPS-only", "KISS-ICP", "our LIO w/o recalibration", "our LIO w/o refinement or recalibration"), parts))


def verdict_planner(res):
    return pair_verdict(pairs(res, "AeroTraj", "AeroTraj-st"), "AeroTraj better than AeroTraj-st", "AeroTraj", "AeroTraj-st")


def ordered(res: dict[str, dict], key: str, labels) -> list[tuple[str, float]]:
    return [(lab, res[lab][key]) for lab in labels if res.get(lab, {}).get(key) is not None]


def verdict_compression(res):
    got = ordered(res, "accuracy_m", [lab for lab in ("lossless", "low", "medium", "high")])
    if len(got) < 2:
        return "not run yet"
    text = ", ".join(f"{lab} {v:.3f}" for lab, v in got)
    monotone = all(a <= b + 1e-9 for (_, a), (_, b) in zip(got, got[1:]))
    return ("holds: accuracy worsens (or stays) with stronger compression: " if monotone
            else "does NOT hold: accuracy is not monotone in the compression level: ") + text + " m"


def verdict_best(res, labels, best: str, what: str, keys=QA):
    got = {lab: res[lab] for lab in labels if res.get(lab, {}).get(keys[0]) is not None}
    if best not in got or len(got) < 2:
        return "not run yet"
    text = ", ".join(f"{lab} {figures(v, keys)}" for lab, v in got.items())
    wins = all(better(got[best], v, keys) for lab, v in got.items() if lab != best)
    side = "" if tuple(keys) == QA else " (shape figures)"
    return (f"holds: {what} is best on accuracy and completeness{side}: " if wins else f"does NOT hold: {what} is not best on both{side}: ") + text


NO_DESKEW = "no deskew"
DESKEWED, RAW, INSTANT, CEILING = "deskewed", "not deskewed", "instantaneous sweeps", "true poses (ceiling)"
FAST = "deskewed, 2 m/s"  # the sweeps table's row at twice the speed


def verdict_speed(res):
    """On the shape figures where the runs have them: the georeferenced ones carry the take-off
    heading's error, which differs from flight to flight by more than speed changes the model."""
    keys = SHAPE if any(r.get(SHAPE[0]) is not None for r in res.values()) else QA
    v = verdict_best(res, [lab for lab in res if not lab.endswith(NO_DESKEW)], "1 m/s", "1 m/s", keys)
    gains = [f"{name} m/s {figures(a, keys)} vs {figures(b, keys)}" for name, a, b in pairs(res, "m/s", f"m/s, {NO_DESKEW}", keys)]
    return v + (f"; deskewed vs not: {', '.join(gains)}" if gains else "")


def verdict_sweeps(res):
    """Issue 18's goals on rolling sweeps, on the shape figures: deskewed within 25 % of the
    true-pose ceiling and at most 0.05 / 0.04 m on every building (0.07 / 0.05 m at 2 m/s), and
    better than not deskewed."""
    ceiling = {name: (a, c) for name, a, c in pairs(res, DESKEWED, CEILING, SHAPE)}
    if not ceiling:
        return "not run yet"
    raw = {name: r for name, _, r in pairs(res, DESKEWED, RAW, SHAPE)}
    fast = {name: r for name, _, r in pairs(res, DESKEWED, FAST, SHAPE)}
    parts = []
    for name, (a, c) in ceiling.items():
        near = all(a[k] <= 1.25 * c[k] + 1e-9 for k in SHAPE)
        goal = a[SHAPE[0]] <= 0.05 and a[SHAPE[1]] <= 0.04
        gain = f", not deskewed {figures(raw[name], SHAPE)}" if name in raw else ""
        at2 = ""
        if name in fast:
            ok2 = fast[name][SHAPE[0]] <= 0.07 and fast[name][SHAPE[1]] <= 0.05
            at2 = f", at 2 m/s {figures(fast[name], SHAPE)} ({'meets' if ok2 else 'misses'} ≤ 0.07/0.05 m)"
        parts.append(f"{name} {figures(a, SHAPE)} vs ceiling {figures(c, SHAPE)}{gain} ({'within' if near else 'NOT within'} 25 %, "
                     f"{'meets' if goal else 'misses'} ≤ 0.05/0.04 m){at2}")
    ok = all("NOT" not in p and "misses" not in p for p in parts)
    return ("holds: " if ok else "does NOT hold on every building: ") + "; ".join(parts)


def verdict_density(res):
    v = verdict_best(res, list(res), "7.5 points/m²", "7.5 points/m²")
    lo, hi = res.get("1 points/m²", {}), res.get("7.5 points/m²", {})
    if lo.get("flight_time_s") and hi.get("flight_time_s"):
        v += f"; the 1 points/m² flight takes {100 * lo['flight_time_s'] / hi['flight_time_s']:.0f} % of the 7.5 one (paper: 31 %)"
    return v


def verdict_trend(res, labels, what: str, claim: str):
    got = ordered(res, "slam_error_m", labels)
    if len(got) < 2:
        return "not run yet" if not any(r.get("skipped") for r in res.values()) else next(r["skipped"] for r in res.values() if r.get("skipped"))
    text = ", ".join(f"{lab} {v:.3f} m" for lab, v in got)
    ok = got[0][1] < got[-1][1]
    return (f"holds: {claim}: " if ok else f"does NOT hold: the SLAM error at {what} {got[0][0]} is not below that at {got[-1][0]}: ") + text


def verdict_distance(res):
    return verdict_trend(res, list(res), "distance", "SLAM error grows with distance")


def verdict_orientation(res):
    return verdict_trend(res, list(res), "orientation", "parallel beats perpendicular")


# ------------------------------------------------------------------------------------ running cases
