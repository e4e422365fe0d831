"""The SLAM-side drift trigger (aerotraj.slam.revisit) on synthetic scans of simple scenes, and in the
frame loop on a simulated flight (slow)."""

import numpy as np
import pytest

from aerotraj.eval.bench_drift import Fault, OnlineRun, synthetic_flight
from aerotraj.slam.drift import DriftConfig
from aerotraj.slam.revisit import RevisitConfig, RevisitMonitor


def _grid(a, b, step):
    return np.arange(a, b + 1e-9, step)


def _box_scene():
    """A 30 m box building, the ground around it and a few poles: (points, outward normals; poles: zero)."""
    parts, normals = [], []
    s, z = _grid(-15, 15, 0.3), _grid(0, 15, 0.3)
    S, Z = np.meshgrid(s, z)
    for axis, sign in ((0, 1), (0, -1), (1, 1), (1, -1)):
        p = np.zeros((S.size, 3))
        p[:, axis], p[:, 1 - axis], p[:, 2] = 15.0 * sign, S.ravel(), Z.ravel()
        n = np.zeros(3)
        n[axis] = sign
        parts.append(p), normals.append(np.tile(n, (len(p), 1)))
    g = _grid(-60, 60, 1.0)
    G = np.array(np.meshgrid(g, g)).reshape(2, -1).T
    G = G[(np.abs(G) > 15.5).any(axis=1)]
    parts.append(np.column_stack([G, np.zeros(len(G))])), normals.append(np.tile([0.0, 0.0, 1.0], (len(G), 1)))
    for x, y in ((48, 10), (-45, 30), (20, -50), (-30, -47), (50, -40), (5, 52)):
        col = np.column_stack([np.full_like(z, x), np.full_like(z, y), z])
        parts.append(col), normals.append(np.zeros_like(col))
    return np.vstack(parts), np.vstack(normals)


def _wall_scene():
    """One long wall along y (x = 15) and the ground: registration cannot tell a slide along it."""
    Y, Z = np.meshgrid(_grid(-100, 100, 0.3), _grid(0, 15, 0.3))
    wall = np.column_stack([np.full(Y.size, 15.0), Y.ravel(), Z.ravel()])
    g = np.array(np.meshgrid(_grid(16, 80, 1.0), _grid(-100, 100, 1.0))).reshape(2, -1).T
    ground = np.column_stack([g, np.zeros(len(g))])
    return np.vstack([wall, ground]), np.vstack([np.tile([1.0, 0, 0], (len(wall), 1)), np.tile([0, 0, 1.0], (len(ground), 1))])


def _scan(scene, position, yaw, rng):
    """Sensor-frame points (sensor at `position`, x ahead by `yaw`) of the surfaces facing it within 60 m."""
    points, normals = scene
    d = points - position
    facing = (np.einsum("ij,ij->i", d, normals) < 0) | ~normals.any(axis=1)
    keep = facing & (np.einsum("ij,ij->i", d, d) < 60.0**2)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return d[keep] @ R + 0.01 * rng.standard_normal((keep.sum(), 3)), R


def _fly(scene, positions, times, offset, config=None) -> RevisitMonitor:
    """The monitor over a flight whose reported positions are off by offset(t) (the fault)."""
    rng = np.random.default_rng(0)
    monitor = RevisitMonitor(config)
    heading = np.diff(positions, axis=0, append=positions[-1:] + positions[-1:] - positions[-2:-1])
    for t, p, h in zip(times, positions, heading):
        points, R = _scan(scene, p, np.arctan2(h[1], h[0]), rng)
        pose = np.eye(4)
        pose[:3, :3], pose[:3, 3] = R, p + offset(t)
        monitor.update(float(t), points, pose)
    return monitor


def _velocity(v, direction, t0):
    u = np.array([np.cos(direction), np.sin(direction), 0.0])
    return lambda t: v * max(t - t0, 0.0) * u


def test_revisit_catches_a_5_cm_per_s_fault_that_gps_misses_and_not_a_clean_flight():
    t0, direction = 60.0, 0.6
    flight = synthetic_flight(0)  # the square around the box at 10 m up, as bench drift flies it
    frames = slice(0, int((t0 + 30.0) * 10), 5)  # 2 Hz
    scene = _box_scene()
    clean = _fly(scene, flight.truth[frames], flight.slam_t[frames], lambda t: np.zeros(3))
    assert clean.fired is None and len(clean.checks) > 20
    assert max(c.residual_m for c in clean.checks) < 0.5 * RevisitConfig().threshold_m
    faulty = _fly(scene, flight.truth[frames], flight.slam_t[frames], _velocity(0.05, direction, t0))
    assert faulty.fired is not None and t0 < faulty.fired.t <= t0 + 12.0, faulty.fired
    assert t0 - 5.0 <= faulty.fired.onset_t <= t0 + 3.0  # extrapolated back along the residual's growth
    # GPS: the same fault on the same flight, followed for a minute, never alarms.
    fault = Fault("velocity", 0.05, t0, direction)
    checks = OnlineRun(synthetic_flight(0, fault), DriftConfig()).until(t0 + 60.0)
    assert checks and not any(c.excessive for c in checks)


@pytest.mark.parametrize("along_wall", [True, False])
def test_a_slide_along_a_flat_wall_is_not_measured_and_cannot_alarm(along_wall):
    times = np.arange(0.0, 60.0, 0.5)
    positions = np.column_stack([np.full_like(times, 35.0), -30.0 + times, np.full_like(times, 10.0)])
    monitor = _fly(_wall_scene(), positions, times, _velocity(0.05, np.pi / 2 if along_wall else 0.0, 30.0))
    assert (monitor.fired is None) == along_wall
    judged = [c for c in monitor.checks if monitor.fired is None or c.t <= monitor.fired.t]
    assert len(judged) > 5 and all(c.constrained_axes == 2 for c in judged)  # the wall's normal and the ground's


def test_config_rejects_bad_values():
    with pytest.raises(ValueError):
        RevisitConfig(threshold_m=0)
    with pytest.raises(ValueError):
        RevisitConfig(unknown=1)


@pytest.mark.slow  # a simulated flight and two frame-loop runs: ~1 min on a shared core
def test_frame_loop_returns_the_drone_on_the_slam_trigger_and_not_on_a_clean_flight():
    from aerotraj.eval.bench_drift_slam import FAULT_T, _simulate, run_loop

    scene, frames = _simulate(60.0, 4)
    clean = run_loop(scene, frames, None)
    assert clean["fired_by"] is None and clean["revisit_checks"] > 10
    faulty = run_loop(scene, frames, (0.05 * np.cos(0.6), 0.05 * np.sin(0.6), 0.0))
    assert faulty["fired_by"] == "revisit" and 0 < faulty["seconds_after_fault"] <= 12.0
    assert -5.0 <= faulty["onset_after_fault_s"] <= 3.0 and faulty["max_gps_segment_rmse_m"] < 3.0
    assert FAULT_T + faulty["seconds_after_fault"] < 60.0
