"""Named buildings and scenes: the paper's six test buildings, two non-convex ones, one per roof
shape, and pitched roofs on the footprints OpenStreetMap is full of (L, T, U, courtyard).

All footprints are centred on the ENU origin; sizes in metres (footprint x-extent by y-extent,
eave height, roof height above the eave):

  small-rect  50 x 50, 20, flat          large-rect  100 x 50, 20, flat
  tall-rect   50 x 50, 40, flat          pentagon    regular, circumradius 32 (side 37.6), 20, flat
  plus        60 span, arms 20 wide, 20, flat
  gabled      50 x 30, eave 15, roof 8 (ridge along x, at 23 m)
  l-shape     60 x 60 minus a 30 x 30 notch (north-east), 20, flat
  courtyard   60 x 60 with a 24 x 24 central courtyard, 20, flat
  hipped      30 x 20 house, eave 8, roof 5          pyramidal  20 x 20 pavilion, eave 10, roof 6
  skillion    40 x 25 warehouse, eave 10, roof 4 (high edge on the north side)
  gambrel     30 x 18 barn, eave 6, roof 7           mansard    40 x 30, eave 15, roof 5
  l-hipped    30 x 24 L house, wings 12 wide, eave 7, roof 4 (hips and a valley: skeleton.py)
  t-gabled    32 x 26 T house, wings 10 wide, eave 6, roof 4 (a gable at each of the three wing ends)
  u-hipped    40 x 30 U block, wings 12 wide around a 16 x 18 yard open to the north, eave 12, roof 5
  courtyard-hipped  40 x 40 with a 16 x 16 central courtyard, eave 10, roof 4 (hipped all round it)
  tower-on-podium   two parts (`aerotraj.world.parts`): a 30 x 20 podium, 8, flat, and on its roof a
                    12 x 12 tower centred 6 m east and 2 m north of it, rising to 30 m, flat

Where SLAM struggles (`HARD_PRESETS`, each with its facade style, `aerotraj.world.facades`):

  glass-tower  20 x 20, 45, flat: a glass curtain wall (mullions every 1.5 m, a floor every 3.75 m
               behind the panes, a core), most LiDAR returns lost on the glass
  warehouse    120 x 30, 10, flat: plain cladding (downpipes, a few dock-door heads), a long
               facade that looks the same all along, so a scan matcher slides along it

Scenes: every building name gives that building in textured surroundings (seed 0); `campus`
puts l-shape (-135, 0), gabled (0, 0), hipped (120, 0) and pentagon (0, 130) >= 80 m
apart, so trees fit between them; `neighbourhood` puts l-hipped (-106, 0), t-gabled (0, 0) and
u-hipped (111, 0), 75 m apart, with trees between them; `flat-wall` is
one 200 m long, 2 m thick, 40 m high wall on flat ground without detail, trees or relief (LiDAR
density tests).
"""

from __future__ import annotations

import math

import numpy as np

from aerotraj.errors import InputError
from aerotraj.world.building import Building
from aerotraj.world.facades import CURTAIN_WALL, PLAIN
from aerotraj.world.parts import PartedBuilding
from aerotraj.world.scene import Scene, make_scene


def rect(w: float, l: float, cx: float = 0.0, cy: float = 0.0) -> np.ndarray:
    return np.array([[-w / 2, -l / 2], [w / 2, -l / 2], [w / 2, l / 2], [-w / 2, l / 2]]) + [cx, cy]


def regular_polygon(n: int, radius: float) -> np.ndarray:
    a = math.pi / 2 + np.arange(n) * 2 * math.pi / n
    return radius * np.column_stack([np.cos(a), np.sin(a)])


def plus_shape(span: float, arm: float) -> np.ndarray:
    s, a = span / 2, arm / 2
    return np.array([[-a, -s], [a, -s], [a, -a], [s, -a], [s, a], [a, a], [a, s], [-a, s], [-a, a], [-s, a], [-s, -a], [-a, -a]])


_BUILDINGS = {
    "small-rect": lambda: Building("small-rect", rect(50, 50), 20.0),
    "large-rect": lambda: Building("large-rect", rect(100, 50), 20.0),
    "tall-rect": lambda: Building("tall-rect", rect(50, 50), 40.0),
    "pentagon": lambda: Building("pentagon", regular_polygon(5, 32.0), 20.0),
    "plus": lambda: Building("plus", plus_shape(60, 20), 20.0),
    "gabled": lambda: Building("gabled", rect(50, 30), 15.0, "gabled", 8.0),
    "l-shape": lambda: Building("l-shape", np.array([[-30, -30], [30, -30], [30, 0], [0, 0], [0, 30], [-30, 30]], float), 20.0),
    "courtyard": lambda: Building("courtyard", rect(60, 60), 20.0, holes=(rect(24, 24)[::-1],)),
    "hipped": lambda: Building("hipped", rect(30, 20), 8.0, "hipped", 5.0),
    "pyramidal": lambda: Building("pyramidal", rect(20, 20), 10.0, "pyramidal", 6.0),
    "skillion": lambda: Building("skillion", rect(40, 25), 10.0, "skillion", 4.0, 0.0),
    "gambrel": lambda: Building("gambrel", rect(30, 18), 6.0, "gambrel", 7.0),
    "mansard": lambda: Building("mansard", rect(40, 30), 15.0, "mansard", 5.0),
    "l-hipped": lambda: Building("l-hipped", np.array([[-15, -12], [15, -12], [15, 0], [-3, 0], [-3, 12], [-15, 12]], float), 7.0, "hipped", 4.0),
    "t-gabled": lambda: Building("t-gabled", np.array([[-5, -13], [5, -13], [5, 3], [16, 3], [16, 13], [-16, 13], [-16, 3], [-5, 3]], float),
                                 6.0, "gabled", 4.0),
    "u-hipped": lambda: Building("u-hipped", np.array([[-20, -15], [20, -15], [20, 15], [8, 15], [8, -3], [-8, -3], [-8, 15], [-20, 15]], float),
                                 12.0, "hipped", 5.0),
    "courtyard-hipped": lambda: Building("courtyard-hipped", rect(40, 40), 10.0, "hipped", 4.0, holes=(rect(16, 16)[::-1],)),
    "tower-on-podium": lambda: PartedBuilding("tower-on-podium", (Building("podium", rect(30, 20), 8.0),
                                                                  Building("tower", rect(12, 12, 6, 2), 22.0, base=8.0))),
    "glass-tower": lambda: Building("glass-tower", rect(20, 20), 45.0),
    "warehouse": lambda: Building("warehouse", rect(120, 30), 10.0),
}
_FACADES = {"glass-tower": CURTAIN_WALL, "warehouse": PLAIN}  # a building preset's facade style when not the detailed one
HARD_PRESETS = tuple(_FACADES)  # where SLAM struggles: most returns lost on glass, a facade without features
PITCHED_SHAPE_PRESETS = ("l-hipped", "t-gabled", "u-hipped", "courtyard-hipped")  # pitched roofs off convex footprints
PARTED_PRESETS = ("tower-on-podium",)  # buildings of several parts (PartedBuilding)
BUILDING_PRESETS = tuple(_BUILDINGS)


def _campus() -> Scene:
    bs = [
        building_preset("l-shape").moved(-135.0, 0.0),
        building_preset("gabled"),
        building_preset("hipped").moved(120.0, 0.0),
        building_preset("pentagon").moved(0.0, 130.0),
    ]
    return make_scene(bs, "campus")


def _demo_campus() -> Scene:
    """The demo's default: three smaller buildings of different shapes and roofs (a flat L-shaped
    office, a gabled hall, a hipped house), 65 m apart so trees stand between them, small enough
    that the whole mission runs in minutes on two cores."""
    office = Building("office", np.array([[-20, -20], [20, -20], [20, 0], [0, 0], [0, 20], [-20, 20]], float), 12.0)
    hall = Building("hall", rect(40, 24), 10.0, "gabled", 6.0)
    house = Building("house", rect(30, 20), 8.0, "hipped", 5.0)
    return make_scene([office.moved(-105.0, 0.0), hall, house.moved(100.0, 0.0)], "demo-campus")


def _neighbourhood() -> Scene:
    """Three houses with pitched roofs on L, T and U footprints, far enough apart for trees."""
    bs = [building_preset("l-hipped").moved(-106.0, 0.0), building_preset("t-gabled"), building_preset("u-hipped").moved(111.0, 0.0)]
    return make_scene(bs, "neighbourhood")


def preset_facades(name: str) -> dict:
    """The facade styles a building preset's scene gives it ({} for the detailed default)."""
    return {name: _FACADES[name]} if name in _FACADES else {}


_SCENES = {name: (lambda n=name: make_scene([building_preset(n)], n, facades=preset_facades(n))) for name in BUILDING_PRESETS}
_SCENES["campus"] = _campus
_SCENES["demo-campus"] = _demo_campus
_SCENES["neighbourhood"] = _neighbourhood
_SCENES["flat-wall"] = lambda: make_scene([Building("flat-wall", rect(200, 2), 40.0)], "flat-wall",
                                          terrain=False, trees=False, detail=False)
SCENE_PRESETS = tuple(_SCENES)


def building_preset(name: str) -> Building | PartedBuilding:
    if name not in _BUILDINGS:
        raise InputError("building", name, f"unknown building preset; one of {list(BUILDING_PRESETS)}")
    return _BUILDINGS[name]()


def scene_preset(name: str) -> Scene:
    if name not in _SCENES:
        raise InputError("scene", name, f"unknown scene preset; one of {list(SCENE_PRESETS)}")
    return _SCENES[name]()
