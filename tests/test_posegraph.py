"""The iSAM2 pose graph (aerotraj.slam.posegraph) on synthetic flights: a 40 m square at 1 m/s and
15 m, frames every 0.4 s, odometry = the true relative motion with an injected yaw-rate bias, GPS
with the simulator's error model (Gauss-Markov bias 1.5 m / 3 m, 120 s; white 0.3 m / 0.5 m).
The pipeline-level checks (real LiDAR, real odometry) are in test_pipeline_robustness and
test_recalibration."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from aerotraj.errors import InputError
from aerotraj.slam.posegraph import PoseGraph, PoseGraphConfig

DT = 0.4


def square(n: int, side: float = 40.0) -> np.ndarray:
    corners = np.array([(0, 0), (side, 0), (side, side), (0, side), (0, 0)], float)
    s = (np.arange(n) * DT) % (4 * side)
    k = (s // side).astype(int)
    xy = corners[k] + (corners[k + 1] - corners[k]) * ((s - k * side) / side)[:, None]
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :2, 3], T[:, 2, 3] = xy, 15.0
    return T


def drifting_odometry(truth: np.ndarray, yaw_bias_deg_s: float) -> np.ndarray:
    step = np.eye(4)
    step[:3, :3] = Rotation.from_euler("z", np.radians(yaw_bias_deg_s) * DT).as_matrix()
    odo = truth.copy()
    for k in range(1, len(truth)):
        odo[k] = odo[k - 1] @ step @ np.linalg.inv(truth[k - 1]) @ truth[k]
    return odo


def gps_fixes(truth: np.ndarray, seed: int, jump_from: float | None = None) -> np.ndarray:
    rng = np.random.default_rng(seed)
    sig_b, sig_w = np.array([1.5, 1.5, 3.0]), np.array([0.3, 0.3, 0.5])
    a = np.exp(-DT / 120.0)
    bias = sig_b * rng.standard_normal(3)
    out = []
    for k, T in enumerate(truth):
        bias = a * bias + sig_b * np.sqrt(1 - a * a) * rng.standard_normal(3)
        out.append(T[:3, 3] + bias + sig_w * rng.standard_normal(3) + ([50.0, 0, 0] if jump_from is not None and k * DT >= jump_from else 0))
    return np.array(out)


def run(odo, truth, gps, config=None, closure=False):
    pg = PoseGraph(config)
    online = np.array([pg.add_frame(k * DT, odo[k], 0, anchor=truth[0] if k == 0 else None, gps=(k * DT, gps[k]),
                                    specific_force=np.array([0, 0, 9.80665])) for k in range(len(odo))])
    if closure:
        pg.anchor(len(odo) - 1, truth[-1])
    return pg, online, pg.poses()


def err(poses, truth):
    e = np.linalg.norm(poses[:, :3, 3] - truth[:, :3, 3], axis=1)
    return float(np.sqrt(np.mean(e**2))), float(e.max())


@pytest.fixture(scope="module")
def flight():
    truth = square(400)  # 160 s: the square once
    return truth, gps_fixes(truth, seed=1)


def test_clean_odometry_is_not_dragged_by_the_gps_bias(flight):
    truth, gps = flight
    odo = drifting_odometry(truth, 0.0)
    pg, online, smoothed = run(odo, truth, gps)
    # Perfect odometry stays within centimetres (5 cm RMS, 11 cm at worst measured): the bias node
    # takes the GPS error, the 1 %-of-distance odometry sigmas let a little of it through.
    assert err(smoothed, truth)[1] < 0.2 and err(online, truth)[1] < 0.2
    assert np.sqrt(np.mean(np.sum((gps - truth[:, :3, 3]) ** 2, axis=1))) > 1.0  # the GPS itself is metres off
    # Fixes treated as independent (no bias node, the full error as white noise) do drag the model.
    naive = PoseGraphConfig(gps_white_h=1.5, gps_white_v=3.0, gps_bias_h=1e-3, gps_bias_v=1e-3)
    _, _, dragged = run(odo, truth, gps, naive)
    assert err(dragged, truth)[0] > 10 * err(smoothed, truth)[0] and err(dragged, truth)[0] > 1.0  # 2.1 m measured
    assert pg.stats["gps"] == len(truth) and pg.stats["gravity"] == len(truth)
    assert pg.summary()["ms_per_update_mean"] > 0


def test_gps_bounds_drift_and_the_origin_closure_removes_it(flight):
    truth, gps = flight
    odo = drifting_odometry(truth, 0.1)  # 16 degrees over the square
    odo_rmse, odo_max = err(odo, truth)
    assert odo_max > 7  # 4.1 m RMS, 7.5 m at worst measured
    _, _, fused = run(odo, truth, gps)
    # GPS alone only pulls the drift towards its bias level (3.0 m RMS measured): metres, not centimetres.
    assert err(fused, truth)[0] < 0.85 * odo_rmse
    _, _, closed = run(odo, truth, gps, closure=True)
    assert err(closed, truth)[0] < 0.2 * err(fused, truth)[0]  # the closure at the origin spreads it out (0.30 m)
    assert err(closed, truth)[1] < 1.0


def test_a_50_m_gps_jump_goes_into_the_bias_not_the_trajectory(flight):
    truth, _ = flight
    odo = drifting_odometry(truth, 0.0)
    gps = gps_fixes(truth, seed=1, jump_from=60.0)
    pg, online, smoothed = run(odo, truth, gps)
    assert err(smoothed, truth)[1] < 0.3 and err(online, truth)[1] < 0.8  # online: 0.5 m for a frame or two at the jump
    bias = pg.gps_bias()
    assert abs(np.median(bias[bias[:, 0] > 80, 1]) - 50) < 5  # absorbed by the bias within a few fixes


def test_bad_input():
    truth = square(10)
    pg = PoseGraph()
    pg.add_frame(0.0, truth[0], 0, anchor=truth[0])
    with pytest.raises(InputError):
        pg.add_frame(0.4, np.full((4, 4), np.nan), 0)
    with pytest.raises(InputError):
        pg.add_frame(0.0, truth[1], 0)  # not after the last frame
    with pytest.raises(InputError):
        pg.anchor(5, truth[0])
    pg.add_frame(0.4, truth[1], 0, gps=(0.4, np.array([np.nan, 0, 0])))  # NaN fix: ignored
    pg.add_frame(0.8, truth[2], 0, gps=(-5.0, truth[2, :3, 3]))  # stale fix: counted, not used
    pg.add_frame(1.2, truth[3], 0, specific_force=np.array([0, 3.0, 9.0]))  # accelerating: no gravity factor
    assert pg.stats["gps"] == 0 and pg.stats["gps_stale"] == 1 and pg.stats["gravity"] == 0
    assert np.isfinite(pg.poses()).all() and len(pg) == 4
    # A session without a known start is held loosely at its odometry pose.
    pg.add_frame(1.6, truth[4], 1)
    assert pg.stats["unanchored_sessions"] == 1 and np.isfinite(pg.poses()).all()
