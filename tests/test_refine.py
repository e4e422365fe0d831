"""Session refinement (aerotraj.slam.refine, aerotraj.slam.refine_online): loop edges between
keyframes undo a drift; poses follow; the online graph, built a pass per keyframe in a worker
process, is as good and the same however fast that worker runs.

The keyframes are simulated OS1-64 scans, 2 m apart, from 70 s of the stand-in loop around
small-rect (a wall, a corner, the next wall), at their true poses. Drift is then laid on the
poses, as the odometry's error grows: a yaw and a shift growing with the distance flown.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from aerotraj.errors import InputError
from aerotraj.slam.refine import Keyframe, RefineConfig, correct_poses, refine_keyframes
from aerotraj.slam.refine_online import OnlineRefinement, SessionRefiner


@pytest.fixture(scope="module")
def keyframes():
    import small_gicp as sg

    from aerotraj.lidar import preset
    from aerotraj.sim.flight import SimConfig, fly
    from aerotraj.eval.bench_odometry import loop_plan
    from aerotraj.world.presets import scene_preset

    world = scene_preset("small-rect")
    flight = fly(world, loop_plan(world, lead_in=6.0), preset("ouster-os1-64"), seed=3, config=SimConfig(duration=70.0, nthreads=1))
    out, last = [], None
    for _, f in flight.strided(5):
        p = f.pose_true[:3, 3]
        if last is None or np.linalg.norm(p - last) >= 2.0:
            pts = flight.true_points(f)  # deskewed as the odometry's keyframes are (here by the true motion)
            r = np.linalg.norm(pts, axis=1)
            cloud = sg.voxelgrid_sampling(pts[(r > 1.0) & (r < 100.0)], 0.6).points()[:, :3]
            out.append(Keyframe(f.t, f.pose_true.copy(), cloud.astype(np.float32)))
            last = p
    return out


def _drifted(keyframes, yaw_per_m=2e-4, shift_per_m=(0.005, 0.0025, 0.001)):
    poses = np.array([k.pose for k in keyframes])
    flown = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1))])
    start = poses[0, :3, 3]
    out = []
    for k, s in zip(keyframes, flown):
        D = np.eye(4)
        D[:3, :3] = Rotation.from_rotvec([0.0, 0.0, yaw_per_m * s]).as_matrix()
        D[:3, 3] = start - D[:3, :3] @ start + np.asarray(shift_per_m) * s
        out.append(Keyframe(k.t, D @ k.pose, k.points))
    return out


def _rmse(poses, keyframes) -> float:
    truth = np.array([k.pose for k in keyframes])
    return float(np.sqrt(np.mean(np.sum((poses[:, :3, 3] - truth[:, :3, 3]) ** 2, axis=1))))


@pytest.fixture(scope="module")
def offline(keyframes):
    """The drifted keyframes refined when the session ends (`online` off)."""
    return refine_keyframes(_drifted(keyframes), RefineConfig(online=False))


def test_loops_undo_a_growing_drift(keyframes, offline):
    assert len(keyframes) >= 25  # 70 s at 1 m/s, one every 2 m
    drifted = _drifted(keyframes)
    before = _rmse(np.array([k.pose for k in drifted]), keyframes)
    result = offline
    after = _rmse(result.poses, keyframes)
    assert before > 0.15  # the drift is real: decimetres by the end
    assert after < 0.05 and after < before / 4, (before, after)
    assert result.loops >= len(keyframes)  # every keyframe after the first 20 s has loops
    np.testing.assert_allclose(result.poses[0], drifted[0].pose, atol=1e-3)  # the known start stays
    # Orientation too: the drifted yaw (0.012 rad at the end) comes out within a few mrad.
    R = np.einsum("nji,njk->nik", np.array([k.pose for k in keyframes])[:, :3, :3], result.poses[:, :3, :3])
    assert np.abs(Rotation.from_matrix(R).as_rotvec()).max() < 0.004


def test_true_poses_stay_put(keyframes):
    result = refine_keyframes(keyframes, RefineConfig(iterations=1))
    assert _rmse(result.poses, keyframes) < 0.02


def test_no_loops_within_the_gap(keyframes):
    """Keyframes nearer in time than the gap are the odometry's own map: no edges, nothing moves."""
    config = RefineConfig(loop_min_gap_s=1e3, iterations=1)
    drifted = _drifted(keyframes)
    result = refine_keyframes(drifted, config)
    assert result.loops == result.tried == 0
    np.testing.assert_allclose(result.poses, np.array([k.pose for k in drifted]), atol=1e-6)


def test_keyframe_times_must_increase(keyframes):
    with pytest.raises(InputError, match="keyframes"):
        refine_keyframes([keyframes[1], keyframes[0]])


def test_frames_follow_their_keyframes():
    """Between keyframes the correction is interpolated in time; outside, the nearest one holds."""
    before = np.tile(np.eye(4), (2, 1, 1))
    after = before.copy()
    after[1, :3, :3] = Rotation.from_rotvec([0.0, 0.0, 0.2]).as_matrix()
    after[1, :3, 3] = [1.0, 0.0, 0.0]
    frames = np.tile(np.eye(4), (4, 1, 1))
    frames[:, :3, 3] = [[5.0, 0.0, 0.0]] * 4
    out = correct_poses([-1.0, 0.0, 5.0, 20.0], frames, [0.0, 10.0], before, after)
    np.testing.assert_allclose(out[0], frames[0])  # before the first keyframe: its correction (none)
    np.testing.assert_allclose(out[1], frames[1])
    half = Rotation.from_rotvec([0.0, 0.0, 0.1]).as_matrix()
    np.testing.assert_allclose(out[2, :3, :3], half, atol=1e-12)
    np.testing.assert_allclose(out[2, :3, 3], half @ [5.0, 0.0, 0.0] + [0.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(out[3], after[1] @ frames[3], atol=1e-12)  # after the last: its correction
    np.testing.assert_allclose(correct_poses([1.0], frames[:1], [], before[:0], after[:0]), frames[:1])


def test_config_round_trips_through_json():
    c = RefineConfig(loop_radius=40.0, iterations=2, online=False, reregister_shift=0.05)
    assert RefineConfig.model_validate_json(c.model_dump_json()) == c
    with pytest.raises(ValueError, match="loop_radius"):
        RefineConfig(loop_radius=-1.0)


def _online(keyframes, config=None):
    refiner = SessionRefiner(config or RefineConfig())
    for k in keyframes:
        refiner.add(k)
    return refiner.finish()


def test_online_undoes_the_drift_as_well_as_offline(keyframes, offline):
    drifted = _drifted(keyframes)
    result = _online(drifted)
    online, at_end = _rmse(result.poses, keyframes), _rmse(offline.poses, keyframes)
    # Both within 3 cm of the truth, not on the same fixed point (the drift is 0.15 m and more).
    assert online < 0.03 and online <= at_end + 0.01, (online, at_end)
    assert result.loops >= len(keyframes) // 3  # `loop_tie`: not every keyframe registers the targets its neighbour has
    np.testing.assert_allclose(result.poses[0], drifted[0].pose, atol=1e-3)
    assert result.end_seconds < result.seconds  # the registrations ran with the passes, not at the end


def test_online_caches_change_the_time_not_the_result(keyframes, monkeypatch):
    """Each keyframe's cloud is computed once at most at the default cache sizes; caches of one entry
    compute them again and again and give the same poses, bit for bit."""
    import aerotraj.slam.refine_online as ro

    calls = []
    cloud = ro.covariance_cloud
    monkeypatch.setattr(ro, "covariance_cloud", lambda points, config: (calls.append(id(points)), cloud(points, config))[1])
    drifted = _drifted(keyframes)
    expected = _online(drifted)
    assert len(calls) == len(set(calls)) > len(drifted) // 2
    calls.clear()
    refiner = SessionRefiner(RefineConfig())
    refiner._clouds.size = refiner._submaps.size = 1
    for k in drifted:
        refiner.add(k)
    result = refiner.finish()
    assert len(calls) > 2 * len(drifted)
    np.testing.assert_array_equal(result.poses, expected.poses)
    assert (result.loops, result.tried) == (expected.loops, expected.tried)


def test_loop_stride_registers_every_kth_keyframe(keyframes):
    """With `loop_stride` 2 only every other keyframe has loops, and the drift is still undone."""
    from aerotraj.slam.refine import loop_targets

    config = RefineConfig(loop_stride=2, loop_tie=0)
    times, positions = np.array([k.t for k in keyframes]), np.array([k.pose[:3, 3] for k in keyframes])
    assert not any(loop_targets(times, positions, i, config) for i in range(1, len(keyframes), 2))
    assert loop_targets(times, positions, len(keyframes) - 1 - (len(keyframes) - 1) % 2, config)
    result = _online(_drifted(keyframes), config)
    assert _rmse(result.poses, keyframes) < 0.03
    assert 0 < result.tried < _online(_drifted(keyframes), RefineConfig(loop_tie=0)).tried * 0.7


def test_loop_tie_skips_targets_a_keyframe_just_before_tied(keyframes):
    """A target within `submap_keyframes` of a loop edge of one of the `loop_tie` keyframes before
    is skipped; with the default tie the drift is undone with fewer registrations than with none."""
    refiner = SessionRefiner(RefineConfig(loop_tie=2, submap_keyframes=5))
    refiner._edges = {2: [40], 3: [10], 4: [], 5: [60]}
    assert refiner._untied([8, 16, 30, 45], 5) == [16, 30, 45]  # 3 and 4 before it: 8 is near 3's edge to 10 (2's are older)
    assert refiner._untied([8, 16, 56, 64, 66], 7) == [8, 16, 66]  # 5 and 6 before it: 56 and 64 near 5's edge to 60
    assert SessionRefiner(RefineConfig(loop_tie=0))._untied([8], 1) == [8]
    drifted = _drifted(keyframes)
    tied, untied = _online(drifted), _online(drifted, RefineConfig(loop_tie=0))
    assert _rmse(tied.poses, keyframes) < 0.03
    assert 0 < tied.tried < 0.9 * untied.tried, (tied.tried, untied.tried)


_SLOW_WORKER = ("import time\n"
                "import aerotraj.slam.refine_online as r\n"
                "add = r.SessionRefiner.add\n"
                "r.SessionRefiner.add = lambda self, k: (time.sleep(0.1), add(self, k))[1]\n"
                "r.serve()\n")


def test_online_result_does_not_depend_on_the_workers_speed(keyframes):
    """The worker process at full speed with the keyframes handed over at once (no backlog limit),
    or slowed by 0.1 s a pass while they arrive every 0.05 s (two sessions; each keyframe then
    waits while more than `max_backlog` 2 passes are left), gives the same poses, bit for bit, as
    the passes run in this process."""
    import sys
    import time

    drifted = _drifted(keyframes)
    half = len(drifted) // 2
    sessions = {0: drifted[:half], 1: drifted[half:]}
    expected = {s: _online(k).poses for s, k in sessions.items()}
    for worker, pause, limit in ((None, 0.0, 0), ([sys.executable, "-c", _SLOW_WORKER], 0.05, 2)):
        refinement = OnlineRefinement(RefineConfig(max_backlog=limit), worker=worker)
        backlog = []
        for s, ks in sessions.items():
            refinement.end_session(s - 1)
            for k in ks:
                refinement.add(s, k)
                backlog.append(refinement._sent - refinement._replies.done)
                time.sleep(pause)
        results = refinement.finish()
        for s in sessions:
            np.testing.assert_array_equal(results[s].poses, expected[s])
        assert max(backlog) > 2 if not limit else max(backlog) <= limit, backlog


def test_online_worker_aligns_each_session_as_it_ends_as_the_end_would(keyframes):
    """With an alignment config the worker aligns each session onto the earlier ones when it ends
    (its drift onset's keyframes left out) and only the last one at `finish`: the same alignments,
    bit for bit, as aerotraj.slam.session_align run on the refined poses at the end."""
    from aerotraj.slam.session_align import SessionAlignConfig, align_sessions, undrifted

    drifted = _drifted(keyframes)
    third = len(drifted) // 3
    sessions = {0: drifted[:third], 1: drifted[third:2 * third], 2: drifted[2 * third:]}
    onsets = {1: sessions[1][len(sessions[1]) // 2].t}  # session 1 drifted from its middle on
    refinement = OnlineRefinement(RefineConfig(max_backlog=0), SessionAlignConfig())
    for s, ks in sessions.items():
        refinement.end_session(s - 1, onsets.get(s - 1))
        for k in ks:
            refinement.add(s, k)
    results = refinement.finish({2: None})
    kept = {s: undrifted(sessions[s], results[s].poses, onsets.get(s)) for s in sessions}
    assert len(kept[1][0]) < len(sessions[1])
    expected = align_sessions({s: c for s, (c, _) in kept.items()}, {s: p for s, (_, p) in kept.items()}, SessionAlignConfig())
    assert [a.session for a in refinement.alignments] == [1, 2]
    for got, want in zip(refinement.alignments, expected):
        assert got.summary() == want.summary()
        np.testing.assert_array_equal(got.transform, want.transform)
    assert refinement.align_seconds >= 0


def test_online_worker_runs_at_the_callers_priority_once_the_last_frame_is_in(keyframes):
    """The worker starts `WORKER_NICE` below its caller's priority (the frames first); `finish` puts
    it back to the caller's, where the system allows it (root may raise a priority)."""
    import os
    import sys
    import threading
    import time

    from aerotraj.slam.refine_online import WORKER_NICE

    if os.geteuid() != 0:
        pytest.skip("only root (or a nice limit that allows it) may raise a process's priority")
    mine = os.getpriority(os.PRIO_PROCESS, 0)
    refinement = OnlineRefinement(RefineConfig(max_backlog=0), worker=[sys.executable, "-c", _SLOW_WORKER])
    for k in keyframes[:8]:
        refinement.add(0, k)
    pid, seen = refinement._process.pid, set()
    finishing = threading.Thread(target=refinement.finish)
    for _ in range(3000):  # the worker's own os.nice at its start, then the caller's at finish
        try:
            seen.add(os.getpriority(os.PRIO_PROCESS, pid))
        except ProcessLookupError:
            break
        if min(mine + WORKER_NICE, 19) in seen and not finishing.is_alive() and finishing.ident is None:
            finishing.start()
        time.sleep(0.005)
    finishing.join()
    assert {min(mine + WORKER_NICE, 19), mine} <= seen, seen


def test_a_frame_waiting_for_the_worker_lends_it_its_priority(keyframes):
    """While a keyframe waits for the worker (more than `max_backlog` passes left), the worker runs
    at the caller's priority, so that a busy process beside them cannot hold both back; then back
    at `WORKER_NICE` below it."""
    import os
    import sys
    import threading
    import time

    from aerotraj.slam.refine_online import WORKER_NICE

    if os.geteuid() != 0:
        pytest.skip("only root (or a nice limit that allows it) may raise a process's priority")
    mine = os.getpriority(os.PRIO_PROCESS, 0)
    low = min(mine + WORKER_NICE, 19)
    refinement = OnlineRefinement(RefineConfig(max_backlog=2), worker=[sys.executable, "-c", _SLOW_WORKER])
    refinement.add(0, keyframes[0])
    pid = refinement._process.pid
    for _ in range(2000):  # until the worker has lowered its own priority
        if os.getpriority(os.PRIO_PROCESS, pid) == low:
            break
        time.sleep(0.005)
    seen, sampling = set(), threading.Event()

    def sample():
        while not sampling.is_set():
            seen.add(os.getpriority(os.PRIO_PROCESS, pid))
            time.sleep(0.002)

    sampler = threading.Thread(target=sample)
    sampler.start()
    for k in keyframes[1:8]:  # 0.1 s a pass: from the fourth on, each keyframe waits
        refinement.add(0, k)
    sampling.set()
    sampler.join()
    after = os.getpriority(os.PRIO_PROCESS, pid)
    refinement.finish()
    assert {mine, low} <= seen and after == low, (seen, after)


def test_online_worker_errors_reach_finish(keyframes):
    import sys

    refiner = SessionRefiner(RefineConfig())
    refiner.add(keyframes[1])
    with pytest.raises(InputError, match="keyframe"):
        refiner.add(keyframes[0])  # times must increase, as offline

    refinement = OnlineRefinement(RefineConfig(), worker=[sys.executable, "-c", "raise SystemExit(3)"])
    refinement.add(0, keyframes[0])
    with pytest.raises(RuntimeError, match="exited with code 3"):
        refinement.finish()
    with pytest.raises(InputError, match="session"):
        refinement = OnlineRefinement(RefineConfig())
        refinement.end_session(0)  # nothing of session 0 yet: nothing to end
        refinement.add(0, keyframes[0])
        refinement.end_session(0)
        refinement.add(0, keyframes[1])
