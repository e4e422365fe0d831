"""The GPS drift detector's operating curve on seeded synthetic flights (part of `aerotraj bench drift`).

Clean flights give the false-alarm rate (a flight alarms if any check fires); each fault seed's
flight starts its fault at a seeded time well into the flight (the alignment has settled) in a
seeded direction, and is followed for `follow_s` after it. The detector is the default one
calibrated for these flights' length (`DriftConfig(flight_duration_s=...)`), so the false-alarm
rate it was asked for is the one measured. The curve repeats the verdicts at the thresholds other
false-alarm rates give, from the same recorded checks.
"""

from __future__ import annotations

import numpy as np

from aerotraj.eval.bench_drift import Fault, OnlineRun, alarms, statistics, synthetic_flight

FAULTS = [Fault("velocity", v) for v in (0.05, 0.1, 0.2, 0.3, 0.5)] + [Fault("scale", s) for s in (0.002, 0.005, 0.01, 0.02)] + \
         [Fault("yaw", w) for w in (0.1, 0.3, 1.0)] + [Fault("jump", d) for d in (2.0, 5.0, 10.0)]
RATES = (0.1, 0.03, 0.01, 0.003, 0.001)
WINDOW_S = 30.0  # the goal: detected within this long after the fault starts
GOAL_RATE = 0.95


def _goal_fault(f: Fault) -> bool:
    """The faults the goal covers: >= 0.2 m/s, or a scale error growing >= 1 %/s."""
    return (f.kind == "velocity" and f.size >= 0.2) or (f.kind == "scale" and f.size >= 0.01)


def record(clean_seeds: int, fault_seeds: int, follow_s: float, config) -> tuple[list[np.ndarray], dict[str, list]]:
    """The checks' statistics: of each clean flight, and of each fault's flights after the fault (with its start)."""
    clean, faults = [], {f.label: [] for f in FAULTS}
    for seed in range(max(clean_seeds, fault_seeds)):
        rng = np.random.default_rng(10_000 + seed)
        start, direction = float(rng.uniform(120.0, 400.0)), float(rng.uniform(0, 2 * np.pi))
        flight = synthetic_flight(seed)
        base = OnlineRun(flight, config)
        before = base.until(start)
        for f in FAULTS if seed < fault_seeds else ():
            fault = Fault(f.kind, f.size, start, direction)
            run = base.fork(flight.with_fault(fault))
            faults[f.label].append((start, statistics(run.until(start + follow_s))))
        if seed < clean_seeds:
            clean.append(statistics(before + base.until(np.inf)))
    return clean, faults


def _detection(runs: list, rho: float, kappa: float | None) -> dict:
    ttd = []
    for start, w in runs:
        hit = w[(w[:, 0] >= start) & alarms(w, rho, kappa), 0]
        ttd.append(float(hit[0] - start) if len(hit) else np.inf)
    ttd = np.array(ttd)

    def pct(q):
        v = float(np.percentile(ttd, q, method="inverted_cdf"))
        return round(v, 1) if np.isfinite(v) else None  # None: not detected within follow_s

    return {"detection_rate": round(float(np.mean(ttd <= WINDOW_S)), 3), "detected_within_follow": round(float(np.mean(np.isfinite(ttd))), 3),
            "ttd_median_s": pct(50), "ttd_p95_s": pct(95)}


def judge(clean: list, faults: dict, rho: float, kappa: float | None) -> dict:
    """False-alarm and detection rates at thresholds (rho, kappa)."""
    per = {label: _detection(runs, rho, kappa) for label, runs in faults.items()}
    goal = [per[f.label]["detection_rate"] for f in FAULTS if _goal_fault(f)]
    return {
        "rho_m": round(rho, 3),
        "kappa_m": None if kappa is None else round(kappa, 3),
        "false_alarm_rate": round(float(np.mean([alarms(w, rho, kappa).any() for w in clean])), 4),
        "detection_rate": round(float(np.mean([p["detection_rate"] for p in per.values()])), 3),
        "detection_rate_goal_faults": round(float(np.mean(goal)), 3),
        "faults": per,
    }


def _segment_only_rho(duration: float, rate: float) -> float:
    """Algorithm 1 alone (no rate test), with the whole false-alarm rate for its threshold."""
    from aerotraj.slam.drift import DriftConfig

    return DriftConfig(flight_duration_s=duration, false_alarm_rate=rate, rate_lag_s=0).rho_m


def operating_curve(clean_seeds: int = 200, fault_seeds: int = 50, follow_s: float = 60.0) -> dict:
    from aerotraj.slam.drift import DriftConfig

    duration = float(synthetic_flight(0).slam_t[-1])
    config = DriftConfig(flight_duration_s=duration)
    clean, faults = record(clean_seeds, fault_seeds, follow_s, config)
    at = judge(clean, faults, config.rho_m, config.kappa_m)
    curve = []
    for rate in RATES:
        other = DriftConfig(flight_duration_s=duration, false_alarm_rate=rate)
        j = judge(clean, faults, other.rho_m, other.kappa_m)
        segment_only = judge(clean, faults, _segment_only_rho(duration, rate), None)
        curve.append({"false_alarm_rate_asked": rate, **{k: j[k] for k in ("rho_m", "kappa_m", "false_alarm_rate", "detection_rate", "detection_rate_goal_faults")},
                      "segment_test_only": {k: segment_only[k] for k in ("rho_m", "false_alarm_rate", "detection_rate", "detection_rate_goal_faults")},
                      "detection_rate_by_kind": {f.label: j["faults"][f.label]["detection_rate"] for f in FAULTS}})
    goal_ok = all(at["faults"][f.label]["detection_rate"] >= GOAL_RATE for f in FAULTS if _goal_fault(f))
    return {
        "flights": {"clean": clean_seeds, "fault_seeds": fault_seeds, "duration_s": round(duration, 1), "fault_start_s": [120.0, 400.0],
                    "follow_s": follow_s, "window_s": WINDOW_S},
        "false_alarm_rate_asked": config.false_alarm_rate,
        "rho_m_for_these_flights": round(config.rho_m, 3),
        "kappa_m_for_these_flights": round(config.kappa_m, 3),
        "rho_m_default": round(DriftConfig().rho_m, 3),  # for a 25-minute session
        "kappa_m_default": round(DriftConfig().kappa_m, 3),
        **{k: at[k] for k in ("false_alarm_rate", "detection_rate", "detection_rate_goal_faults", "faults")},
        "operating_curve": curve,
        "goals": {"false_alarm_rate_max": 0.01, "goal_faults_detected_within_30s_min": GOAL_RATE,
                  "false_alarms_met": at["false_alarm_rate"] <= 0.01, "detection_met": goal_ok},
    }
