"""Batched PointGoal envs over a set of scene specs, for collection and evaluation."""
from __future__ import annotations

import functools

import jax
import numpy as np

from mjx_envs import task, wrappers
from mjx_envs.scene.core import pad_scene, stack_scenes
from mjx_envs.scene.families import make_scene


@functools.lru_cache(maxsize=64)
def load_scene(spec: str, n_episodes: int):
    """(Scene, Episodes) of a spec; cached, generation is deterministic."""
    return make_scene(spec, n_episodes=n_episodes)


def _common_sizes(scenes) -> tuple[int, int, int]:
    return tuple(max(s.sizes[i] for s in scenes) for i in range(3))


def pool_sizes(specs, n_episodes: int) -> tuple[int, int, int]:
    """Padded (boxes, cylinders, triangles) that fit every scene of ``specs``.

    Padding windows of a scene pool to these sizes lets them share one compiled env step.
    """
    return _common_sizes([load_scene(s, n_episodes)[0] for s in specs])


def _pool(episodes, n: int) -> task.Episode:
    idx = np.arange(n) % len(episodes)
    return task.Episode(start=np.asarray(episodes.start)[idx], goal=np.asarray(episodes.goal)[idx],
                        geodesic=np.asarray(episodes.geodesic)[idx])


def env_scenes(specs, num_envs: int, n_episodes: int, sizes=None):
    """Scene batch [num_envs] (env i gets spec i mod len(specs)), episode pools [num_envs, E], template.

    Scenes are padded to ``sizes`` (default: the smallest that fits ``specs``).
    """
    loaded = [load_scene(s, n_episodes) for s in specs]
    sizes = _common_sizes([sc for sc, _ in loaded]) if sizes is None else tuple(sizes)
    scenes = [pad_scene(sc, sizes) for sc, _ in loaded]
    per_env = [i % len(specs) for i in range(num_envs)]
    pools = [_pool(loaded[j][1], n_episodes) for j in per_env]
    pool_batch = jax.tree.map(lambda *xs: np.stack(xs), *pools)
    return stack_scenes([scenes[j] for j in per_env]), pool_batch, scenes[0]


def batched_env(template, max_time: float):
    """Auto-resetting, vmapped PointGoal for scenes padded like ``template``."""
    return wrappers.VmapWrapper(wrappers.AutoResetWrapper(task.PointGoal(template, task.PointGoalConfig(max_time=max_time))))
