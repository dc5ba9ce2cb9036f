"""Batching and auto-reset around the single-instance ``task.PointGoal``.

``VmapWrapper(env)``: ``reset(keys, scenes, episodes)`` / ``step(states, trajectories)``
over a leading batch axis; every env has its own scene (a stacked ``Scene`` batch of one
family) and its own episode.

``AutoResetWrapper(env)``: each env keeps a pool of episodes of its scene; when an
episode ends, the env restarts at a random episode of its pool within the same tick (the
finished episode's metrics are returned in that tick's state) and is rendered once.
Compose as ``VmapWrapper(AutoResetWrapper(env))``.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mjx_envs.task import EnvState, Episode, PointGoal, metrics


class VmapWrapper:
    """Vectorises ``reset`` and ``step`` of a single-instance env over a leading batch axis."""

    def __init__(self, env):
        self.env = env

    def reset(self, keys: jax.Array, scenes, episodes):
        return jax.vmap(self.env.reset)(keys, scenes, episodes)

    def step(self, states, trajectories: jax.Array):
        return jax.vmap(self.env.step)(states, trajectories)


@struct.dataclass
class AutoResetState:
    env: EnvState  # the running episode
    pool: Episode  # (E,) episodes to restart from
    ended: jax.Array  # an episode ended during this tick
    finished: dict  # metrics and reason of the episode that ended (valid where ``ended``)
    episodes: jax.Array  # episodes completed so far
    rng: jax.Array

    @property
    def obs(self):
        return self.env.obs


def _pick(pool: Episode, key: jax.Array) -> Episode:
    i = jax.random.randint(key, (), 0, pool.geodesic.shape[0])
    return jax.tree.map(lambda x: x[i], pool)


class AutoResetWrapper:
    """Restarts a finished episode from a random one of the env's episode pool."""

    def __init__(self, env: PointGoal):
        self.env = env

    def _finished(self, state: EnvState) -> dict:
        return {**metrics(state, self.env.cfg.tick), "reason": state.reason}

    def reset(self, key: jax.Array, scene, pool: Episode) -> AutoResetState:
        k_pick, k_env, key = jax.random.split(key, 3)
        state = self.env.reset(k_env, scene, _pick(pool, k_pick))
        finished = jax.tree.map(jnp.zeros_like, self._finished(state))
        return AutoResetState(state, pool, jnp.bool_(False), finished, jnp.int32(0), key)

    def step(self, state: AutoResetState, trajectory: jax.Array) -> AutoResetState:
        env = self.env
        k_pick, k_env, key = jax.random.split(state.rng, 3)
        after = env.advance(state.env, trajectory)
        fresh = env.init(k_env, after.scene, _pick(state.pool, k_pick))
        nxt = env.observe(jax.tree.map(lambda f, a: jnp.where(after.done, f, a), fresh, after))
        return state.replace(env=nxt, ended=after.done, finished=self._finished(after),
                             episodes=state.episodes + after.done, rng=key)
