"""`aerotraj bench faults` at small scale: the real service and client in their own processes on
loopback, three injections of each kind (service and client killed, torn and failed log writes)."""

from __future__ import annotations

from aerotraj.eval.bench_faults import KINDS, run, schedule


def test_schedule_is_seeded_and_shares_the_kinds():
    plan = schedule(200, seed=5)
    assert plan == schedule(200, seed=5) and plan != schedule(200, seed=6)
    assert {k: sum(i.kind == k for i in plan) for k in KINDS} == {k: 50 for k in KINDS}


def test_no_acked_frame_lost_or_processed_twice_under_faults():
    r = run(injections=12, seed=1)
    assert {k: r["kinds"][k]["injections"] for k in KINDS} == {k: 3 for k in KINDS}
    assert r["total"] == {"injections": 12, **{name: 0 for name in r["total"] if name != "injections"}}, r["total"]
    assert r["frames"]["acked"] == r["frames"]["processed"] > 12 and r["frames"]["skipped_by_pipeline"] == 0
    assert r["service_runs"] == 1 + 3 + 3 and r["client_runs"] == 1 + 3  # every kill really restarted one
    assert r["kinds"]["disk_full"]["failed_writes"] >= 3 and not r["meets_goal"]  # fewer than 200 injections
