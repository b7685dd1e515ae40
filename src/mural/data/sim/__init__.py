"""The built-in LiDAR simulator: scene recipes, a world of meshes, a spinning ray-cast sensor."""

from mural.data.sim.geometry import points_in_boxes, points_in_boxes_mask
from mural.data.sim.lidar import CastScene, Lidar, MeshLayer, Scan
from mural.data.sim.recipe import Recipe, RecipeError, load_recipe, recipe_names, recipe_seeds
from mural.data.sim.scene import EgoPath, generate_world, iter_frames, recipe_frames, simulate_scene
from mural.data.sim.world import SceneObject, World, build_cast_scene, make_distractor, make_target

__all__ = [
    "CastScene",
    "EgoPath",
    "Lidar",
    "MeshLayer",
    "Recipe",
    "RecipeError",
    "Scan",
    "SceneObject",
    "World",
    "build_cast_scene",
    "generate_world",
    "iter_frames",
    "load_recipe",
    "make_distractor",
    "make_target",
    "recipe_frames",
    "points_in_boxes",
    "points_in_boxes_mask",
    "recipe_names",
    "recipe_seeds",
    "simulate_scene",
]
