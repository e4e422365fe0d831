"""The drift detector's thresholds from the GPS error model, checked on seeded synthetic flights
(aerotraj.slam.drift_threshold; the flights: aerotraj.eval.bench_drift)."""

import json

import numpy as np
import pytest

from aerotraj.errors import InputError
from aerotraj.eval.bench_drift import Fault, OdometryError, OnlineRun, alarms, odometry_drift_pct, receiver_gps, statistics, synthetic_flight
from aerotraj.sim.sensors import GpsConfig
from aerotraj.slam.drift import DriftConfig, DriftDetector
from aerotraj.slam.drift_threshold import GpsErrorModel, Schedule, calibrated_thresholds, flight_maxima

SHORT = dict(flight_duration_s=300.0)  # a cheap Monte Carlo


def test_thresholds_follow_the_gps_error_model():
    base = DriftConfig(**SHORT)
    noisier = DriftConfig(gps=GpsErrorModel(bias=2.5), **SHORT)
    assert noisier.rho_m > base.rho_m + 0.5 and noisier.kappa_m > base.kappa_m + 0.3
    doubled = DriftConfig(gps=GpsErrorModel(bias=3.0, noise=0.6), **SHORT)  # every horizontal sigma x2: thresholds x2
    assert doubled.rho_m == pytest.approx(2 * base.rho_m, rel=1e-3) and doubled.kappa_m == pytest.approx(2 * base.kappa_m, rel=1e-3)
    longer = DriftConfig(flight_duration_s=600.0)
    stricter = DriftConfig(false_alarm_rate=0.003, **SHORT)
    assert longer.rho_m > base.rho_m and stricter.rho_m > base.rho_m and stricter.kappa_m > base.kappa_m
    # Deterministic, and an override stays what it was given.
    assert DriftConfig(**SHORT).rho_m == base.rho_m
    given = DriftConfig(rho_m=7.5, **SHORT)
    assert given.rho_m == 7.5 and given.given("rho_m") and not base.given("rho_m")
    assert DriftConfig.model_validate_json(given.model_dump_json()) == given
    assert DriftConfig.model_validate_json(base.model_dump_json()) == base
    assert DriftConfig(rate_lag_s=0, **SHORT).kappa_m is None
    with pytest.raises(InputError, match="false_alarm_rate"):
        calibrated_thresholds(GpsErrorModel(), Schedule(20.0, 1.0, 300.0, 10, 30, False), 1.5)
    with pytest.raises(ValueError):
        DriftConfig(false_alarm_rate=0.0)


def test_thresholds_are_kept_on_disk_for_the_next_process(tmp_path, monkeypatch):
    import aerotraj.slam.drift_threshold as dt

    monkeypatch.setenv("AEROTRAJ_CACHE_DIR", str(tmp_path))
    model, schedule = GpsErrorModel(bias=1.7), Schedule(20.0, 1.0, 120.0, 10, 30, False, 30.0)
    drawn = []
    monkeypatch.setattr(dt, "flight_maxima", lambda *a, **k: drawn.append(a) or flight_maxima(*a, **k))
    dt.calibrated_thresholds.cache_clear()
    first = dt.calibrated_thresholds(model, schedule, 0.02, flights=2000)
    (entry,) = tmp_path.glob("drift-thresholds-*.json")
    assert not list(tmp_path.glob(".*")) and len(drawn) == 1  # no temporary file left
    dt.calibrated_thresholds.cache_clear()  # as a new process would start
    assert dt.calibrated_thresholds(model, schedule, 0.02, flights=2000) == first and len(drawn) == 1
    # A different model or seed is its own entry; a damaged entry is drawn again and replaced.
    dt.calibrated_thresholds(model, schedule, 0.02, flights=2000, seed=1)
    assert len(drawn) == 2 and len(list(tmp_path.glob("drift-thresholds-*.json"))) == 2
    entry.write_text("{not json")
    dt.calibrated_thresholds.cache_clear()
    assert dt.calibrated_thresholds(model, schedule, 0.02, flights=2000) == first and len(drawn) == 3
    assert json.loads(entry.read_text())["thresholds"] == list(first)
    dt.calibrated_thresholds.cache_clear()


def test_a_receiver_better_than_the_odometry_stops_the_thresholds_at_its_floor():
    rtk = GpsErrorModel(bias=0.01, noise=0.008, tau=60.0, bias_v=0.015, noise_v=0.012)
    raw = DriftConfig(gps=rtk, odometry_rho_m=0.0, odometry_kappa_m=0.0, **SHORT)
    assert raw.rho_m < 0.1 and raw.kappa_m < 0.1  # the GPS model alone: centimetres
    floored = DriftConfig(gps=rtk, **SHORT)
    assert (floored.rho_m, floored.kappa_m) == (floored.odometry_rho_m, floored.odometry_kappa_m)
    # Above the largest the odometry's own error gave over 80 default-length RTK sessions (0.53 / 0.24 m, docs/measurements.md).
    assert (floored.odometry_rho_m, floored.odometry_kappa_m) == (0.55, 0.25)
    assert DriftConfig(**SHORT).rho_m > DriftConfig().odometry_rho_m  # a code receiver's are its own
    # Scaled to the std_h an RTK receiver reports, too.
    assert DriftConfig(**SHORT).thresholds(0.0128) == (floored.odometry_rho_m, floored.odometry_kappa_m)


def test_detector_scales_the_model_to_the_reported_std():
    config = DriftConfig(**SHORT)
    flight = synthetic_flight(0, gps=GpsConfig(bias_h=3.0, bias_v=6.0, noise_h=0.6, noise_v=1.0))  # fixes report twice the model's std_h
    run = OnlineRun(flight, config)
    run.until(60.0)
    assert run.detector.rho_m == pytest.approx(2 * config.rho_m, rel=1e-6)
    assert run.detector.kappa_m == pytest.approx(2 * config.kappa_m, rel=1e-6)
    fixed = DriftDetector(DriftConfig(rho_m=6.0, kappa_m=4.0, **SHORT), flight.frame)
    fixed.update(flight.slam_t[:600], flight.slam[:600], [f for f in flight.fixes if f.t <= flight.slam_t[599]])
    assert (fixed.rho_m, fixed.kappa_m) == (6.0, 4.0)  # overrides are not rescaled


def test_false_alarm_rate_asked_for_holds_on_seeded_clean_flights():
    """At a 50 % rate for the three tests together fewer than half the clean flights alarm, but
    not none (the position tests' derivation leaves the rotation's absorption out, the Doppler
    test's union bound takes its overlapping windows as if apart: both err safe); at 5 %, almost none."""
    one_lap = dict(heights=(10.0,))
    duration = float(synthetic_flight(0, **one_lap).slam_t[-1])
    kw = dict(flight_duration_s=duration, check_period_s=5.0)  # the detector checks as the derivation assumed
    half, few = DriftConfig(false_alarm_rate=0.5, **kw), DriftConfig(false_alarm_rate=0.05, **kw)
    stats = [statistics(OnlineRun(synthetic_flight(seed, **one_lap), half).until(np.inf)) for seed in range(20)]
    at_half = np.mean([alarms(s, half.rho_m, half.kappa_m, half.velocity_threshold()).any() for s in stats])
    at_few = np.mean([alarms(s, few.rho_m, few.kappa_m, few.velocity_threshold()).any() for s in stats])
    assert 0.1 <= at_half <= 0.6
    assert at_few <= 0.1


def test_a_03_m_s_fault_is_detected_within_30_s():
    config = DriftConfig()  # the default: calibrated for 25-minute sessions
    for seed in range(5):
        start = 150.0 + 40 * seed
        fault = Fault("velocity", 0.3, start, direction=1.3 * seed)
        checks = OnlineRun(synthetic_flight(seed, fault), config).until(start + 30.0)
        fired = [c.t for c in checks if c.excessive]
        assert fired and start <= fired[0] <= start + 30.0, f"seed {seed}: first alarm {fired[:1]}, fault from {start}"


def test_the_odometry_error_model_drifts_as_the_odometry_bench_measures():
    assert 0.045 <= odometry_drift_pct(seeds=100) <= 0.065  # aerotraj bench slam: 0.054 % of the distance flown
    assert odometry_drift_pct(OdometryError(walk_m=0.0, yaw_walk_rad=0.0, corner_step_m=0.0)) == 0.0


def test_an_rtk_flight_with_the_odometry_error_alarms_under_the_gps_model_alone_not_under_the_floors():
    """The odometry's own drift passes the centimetre thresholds an RTK receiver's model gives."""
    one_lap = dict(heights=(10.0,), gps=receiver_gps("rtk"))
    config = DriftConfig(flight_duration_s=float(synthetic_flight(0, **one_lap).slam_t[-1]))
    raw = config.model_copy(update=dict(odometry_rho_m=0.0, odometry_kappa_m=0.0))
    true_shape = [statistics(OnlineRun(synthetic_flight(seed, odometry=None, **one_lap), config).until(np.inf)) for seed in range(2)]
    own_error = [statistics(OnlineRun(synthetic_flight(seed, **one_lap), config).until(np.inf)) for seed in range(2)]
    std_h = synthetic_flight(0, **one_lap).fixes[0].std_h
    assert not any(alarms(s, *raw.thresholds(std_h)).any() for s in true_shape)
    assert all(alarms(s, *raw.thresholds(std_h)).any() for s in own_error)
    assert not any(alarms(s, *config.thresholds(std_h)).any() for s in own_error)
