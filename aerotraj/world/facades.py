"""Facade styles besides the default masonry detail (`aerotraj.world.detail`): a glass curtain
wall and a warehouse's plain cladding, what the hard presets (`glass-tower`, `warehouse`) are
built of. A scene maps a building's name to its style (`Scene.facades`); the default is DETAILED.

* curtain-wall: the walls are glass panes (label GLASS; what a LiDAR makes of them is the
  simulator's, `aerotraj.sim.glass`) held by aluminium mullion caps every MODULE m (a unitised
  curtain wall's 1.2-1.8 m panel module, one storey-high unit each) and a transom cap at every floor edge, a few centimetres
  proud of the glass; behind the glass a floor slab at every storey, its edge SLAB_SETBACK behind
  the panes, and a concrete core of CORE_FRACTION the footprint's size (label INTERIOR). The
  truth is the facade itself (the panes, mullions and transoms), not the interior.
* plain: profiled metal cladding, flat at a LiDAR's scale: downpipes every 20-30 m and a few
  loading-dock door heads on the longest wall, nothing else (the masonry style's ledges,
  pilasters and window frames are what a warehouse lacks).
"""

from __future__ import annotations

import numpy as np

from aerotraj.errors import require
from aerotraj.world.building import Building
from aerotraj.world.detail import Box, _box, wall_frames
from aerotraj.world.mesh import FACADE_DETAIL, GLASS, INTERIOR, WALL, SceneMesh

DETAILED, CURTAIN_WALL, PLAIN = "detailed", "curtain-wall", "plain"
FACADE_STYLES = (DETAILED, CURTAIN_WALL, PLAIN)
STOREY = 3.75  # m, an office tower's floor-to-floor height (3.5-4.0 m); fitted to the height per building
MODULE = 1.5  # m between mullions
MULLION_WIDTH, MULLION_DEPTH = 0.065, 0.10  # m, a mullion cap's face and projection
TRANSOM_HEIGHT, TRANSOM_DEPTH = 0.065, 0.05
SLAB_THICKNESS, SLAB_SETBACK = 0.3, 0.15  # m
CORE_FRACTION = 0.4  # the core's footprint: the building's scaled by this about its centroid


def wall_label(style: str) -> int:
    return GLASS if style == CURTAIN_WALL else WALL


def _walls(b: Building):
    """(origin at the wall's start on the base, unit direction u, outward normal n, length) per wall."""
    for ring, k, u, n, L in wall_frames(b):
        yield np.array([ring[k][0], ring[k][1], b.base]), u, n, L


def storeys(b: Building) -> np.ndarray:
    """Heights above the base of the floor edges: every storey of about STOREY m below the roof."""
    n = max(1, round(b.height / STOREY))
    return np.arange(1, n) * (b.height / n)


def styled_boxes(b: Building, style: str, rng: np.random.Generator) -> list[Box]:
    """The facade boxes of a curtain-wall or plain building (the roof's are `detail.roof_boxes`)."""
    require(style in (CURTAIN_WALL, PLAIN), "facade", style, f"must be one of {[CURTAIN_WALL, PLAIN]} here")
    require(style == PLAIN or (b.roof_shape == "flat" and not b.holes), "facade", style,
            "a curtain wall needs a flat roof and no courtyard (walls of one height around one core)")
    return _curtain_wall(b) if style == CURTAIN_WALL else _plain(b, rng)


def _curtain_wall(b: Building) -> list[Box]:
    """Storey-high units (a unitised curtain wall): each floor's mullions, a transom at each floor edge."""
    boxes = []
    levels = np.r_[0.0, storeys(b), b.height]
    for o, u, n, L in _walls(b):
        k = max(1, round(L / MODULE))
        for e in np.linspace(0.0, L, k + 1):
            lo, hi = max(0.0, e - MULLION_WIDTH / 2), min(L, e + MULLION_WIDTH / 2)
            boxes += [_box(o, u, n, lo, hi, z0, z1, 0.0, MULLION_DEPTH, FACADE_DETAIL, 3) for z0, z1 in zip(levels[:-1], levels[1:])]
        for z in levels[1:-1]:
            boxes.append(_box(o, u, n, 0.0, L, z - TRANSOM_HEIGHT / 2, z + TRANSOM_HEIGHT / 2, 0.0, TRANSOM_DEPTH, FACADE_DETAIL, 3))
    return boxes


def _plain(b: Building, rng: np.random.Generator) -> list[Box]:
    boxes = []
    walls = list(_walls(b))
    longest = max(range(len(walls)), key=lambda i: walls[i][3])
    top = float(min(b.roof_z(*b.footprint.T).min(), b.eave)) - b.base
    for i, (o, u, n, L) in enumerate(walls):
        for e in np.arange(rng.uniform(2.0, 8.0), L - 1.0, rng.uniform(20.0, 30.0)):
            boxes.append(_box(o, u, n, e - 0.06, e + 0.06, 0.0, top, 0.0, 0.12, FACADE_DETAIL, 3))  # a downpipe
        if i == longest and L > 30.0:
            for c in np.linspace(0.0, L, int(L // 30.0) + 2)[1:-1] + rng.uniform(-3.0, 3.0):
                boxes.append(_box(o, u, n, c - 1.9, c + 1.9, 4.5, 4.9, 0.0, 0.3, FACADE_DETAIL, 3))  # a dock door's head
    return boxes


def interior_mesh(b: Building, style: str) -> SceneMesh | None:
    """What stands behind a curtain wall (label INTERIOR): the floor slabs and the core; None for
    the other styles."""
    import shapely
    from shapely.geometry.polygon import orient

    if style != CURTAIN_WALL:
        return None
    slab = orient(b.polygon.buffer(-SLAB_SETBACK, join_style="mitre"), 1)
    core = orient(shapely.affinity.scale(b.polygon, CORE_FRACTION, CORE_FRACTION, origin="centroid"), 1)
    solids = [Building(f"{b.name}-core", np.asarray(core.exterior.coords)[:-1], b.height, base=b.base)]
    for z in storeys(b):
        solids.append(Building(f"{b.name}-slab", np.asarray(slab.exterior.coords)[:-1], SLAB_THICKNESS, base=b.base + z - SLAB_THICKNESS,
                               holes=tuple(np.asarray(h.coords)[:-1] for h in slab.interiors)))
    parts = [s.mesh() for s in solids]
    for p in parts:
        p.labels[:] = INTERIOR
    return SceneMesh.concatenate(parts)
