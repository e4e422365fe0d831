"""The safe-connection tests of the planner (aerotraj.plan.clearance.SafeConnector) on UPM's office
among the Helsinki block (tests/data/helsinki-block.osm): `segments_ok`, which measures only the
samples that no measured neighbour vouches for, gives the verdict of measuring every sample, and
`find_many`, the batched detours, gives each pair the detour `find` gives it alone, every leg safe."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from aerotraj.plan.clearance import Clearance, SafeConnector
from aerotraj.world.building import read_buildings
from aerotraj.world.neighbours import among

OSM = Path(__file__).parent / "data" / "helsinki-block.osm"
DISTANCE = 20.0


@pytest.fixture(scope="module")
def upm():
    got = read_buildings(OSM)
    b = among(got.buildings[0], got.buildings, DISTANCE)
    assert b.osm_id == "way/224479206"
    return b


def _every_sample_ok(connector: SafeConnector, A, B, step=0.5) -> np.ndarray:
    out = []
    for a, b in zip(A, B):
        k = max(1, int(np.ceil(np.linalg.norm(b - a) / step)))
        pts = a + (np.arange(k + 1) / k)[:, None] * (b - a)
        out.append(bool((connector.clearance.distance(pts) >= connector.limit).all()))
    return np.array(out)


def _segments(building, rng, count):
    """Segments from points at about the stand-off (waypoints) to others near or across the building."""
    lo, hi = np.asarray(building.polygon.bounds[:2]), np.asarray(building.polygon.bounds[2:])
    cl = Clearance(building)
    near = cl.pushed_out(np.column_stack([rng.uniform(lo - 5, hi + 5, (4 * count, 2)), rng.uniform(2, 30, 4 * count)]), DISTANCE)
    A = near[:count]
    B = np.where(rng.random((count, 1)) < 0.5, near[count:2 * count],
                 A + rng.normal(0, 6, (count, 3)))  # long ones across, short ones beside
    return A, B


@pytest.mark.parametrize("margin", [1.0, 2.0])
def test_segments_ok_is_the_verdict_of_every_sample(upm, margin):
    connector = SafeConnector(upm, Clearance(upm), DISTANCE, margin)
    A, B = _segments(upm, np.random.default_rng(int(margin)), 300)
    got, want = connector.segments_ok(A, B), _every_sample_ok(connector, A, B)
    assert np.array_equal(got, want) and want.any() and not want.all()


def test_find_many_gives_each_pair_its_own_detour(upm):
    connector = SafeConnector(upm, Clearance(upm), DISTANCE, 1.0)
    A, B = _segments(upm, np.random.default_rng(5), 60)
    many = connector.find_many(A, B)
    assert any(v is None for v in many) and any(v is not None and len(v) for v in many)
    for a, b, via in zip(A, B, many):
        one = connector.find(a, b)
        assert (one is None) == (via is None)
        if via is not None:
            assert np.array_equal(one, via)
            path = np.vstack([a, via, b])
            assert _every_sample_ok(connector, path[:-1], path[1:]).all()
