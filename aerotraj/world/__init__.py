"""The simulated world: buildings (OSM roof shapes), textured scenes, presets, ground truth."""

from aerotraj.world.building import ROOF_SHAPES, Building, load_buildings
from aerotraj.world.mesh import SceneMesh
from aerotraj.world.presets import BUILDING_PRESETS, SCENE_PRESETS, building_preset, scene_preset
from aerotraj.world.scene import Scene, make_scene
from aerotraj.world.solid import Face

__all__ = ["ROOF_SHAPES", "Building", "Face", "load_buildings", "SceneMesh", "BUILDING_PRESETS", "SCENE_PRESETS",
           "building_preset", "scene_preset", "Scene", "make_scene"]
