"""Scenes: padded primitive arrays (``core``), families and specs, USD / mesh import, episodes, grid."""
from mjx_envs.scene.core import Parts, Scene, empty_scene, pad_scene, stack_scenes
from mjx_envs.scene.episodes import Episodes, NoReachableEpisode, read_pairs, write_pairs
from mjx_envs.scene.families import FAMILIES, generate, make_scene
from mjx_envs.scene.grid import Grid, GridConfig, geodesic, occupancy

__all__ = ["Episodes", "FAMILIES", "Grid", "GridConfig", "NoReachableEpisode", "Parts", "Scene", "empty_scene",
           "generate", "geodesic", "make_scene", "occupancy", "pad_scene", "read_pairs", "stack_scenes",
           "write_pairs"]
