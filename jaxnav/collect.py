"""Collection: the current policy drives batched MJX envs; every sampled group is scored.

One jitted tick: observations in NavDP's layout -> sampler (G candidates per env) -> the
depth-image reward of every candidate (scored, not executed) -> the executed candidate
(NavDP's critic pick by default) -> env step with auto-reset. The host loop stores every
``store_every``-th tick's groups in the buffer, keyed by episode, until enough episodes
have finished.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from jaxnav import reward, sampler
from jaxnav.config import PolicyConfig
from jaxnav.grpo import GRPOConfig
from jaxnav.update import groups_from_samples

EXECUTED = ("critic", "reward", "random")


@dataclass(frozen=True)
class CollectConfig:
    episodes: int = 130  # N_ep finished episodes per iteration
    num_envs: int = 16
    store_every: int = 1  # store every k-th tick's groups
    max_episode_time: float = 120.0  # s
    max_ticks: int = 100_000  # safety bound on ticks per collection
    executed: str = "critic"  # which candidate the robot follows: NavDP's critic pick, best reward, random
    precision: str = "tf32"  # the sampler's; as the update's default, so the first ratios are ~1
    episodes_per_scene: int = 32  # start/goal pool size per scene


def policy_observation(obs, cfg: PolicyConfig) -> sampler.Observation:
    """Env observation (NavDP's 224 layout, batched) -> the policy's input size and memory."""
    images = obs.rgb[:, -cfg.memory_size:]
    depth = obs.depth
    s = cfg.image_size
    if images.shape[-2] != s:
        images = jax.image.resize(images, (*images.shape[:2], s, s, 3), "linear")
        depth = jax.image.resize(depth, (depth.shape[0], s, s, 1), "linear")
    return sampler.Observation(images=images, depth=depth, goal=obs.goal)


def choose(samples: sampler.Samples, rewards, rule: str, key) -> jax.Array:
    """Index [B] of the executed candidate."""
    if rule == "critic":
        return samples.best
    if rule == "reward":
        return jnp.argmax(rewards, axis=-1)
    if rule == "random":
        return jax.random.randint(key, samples.best.shape, 0, samples.critic.shape[-1])
    raise ValueError(f"executed must be one of {EXECUTED}, got {rule!r}")


def make_tick(policy_cfg: PolicyConfig, cfg: CollectConfig, reward_cfg: reward.RewardConfig, grpo_cfg: GRPOConfig, env):
    """Jitted ``tick(params, env_state, key) -> (env_state, groups, ended, finished)``.

    The stored chain log-likelihoods use ``grpo_cfg.std_floor``, as the update's do."""

    @jax.jit
    def tick(params, state, key):
        k_noise, k_pick = jax.random.split(key)
        obs = state.obs
        pobs = policy_observation(obs, policy_cfg)
        g = policy_cfg.num_samples
        noise = sampler.draw_noise(k_noise, policy_cfg, obs.goal.shape[0], g)
        samples = sampler.sample(params, policy_cfg, pobs, noise, precision=cfg.precision,
                                 std_floor=grpo_cfg.std_floor)
        traj_xy = jnp.cumsum(samples.actions / 4.0, axis=-2)[..., :2]  # before the short-trajectory rule
        occ, infl = jax.vmap(lambda d: reward.occupancy_grids(d, reward_cfg))(obs.depth)
        terms = jax.vmap(lambda t, goal, o, i: reward.reward_terms(t, goal, o, i, reward_cfg))(
            traj_xy, obs.goal, occ, infl)
        rewards = reward.total(terms)
        pick = choose(samples, rewards, cfg.executed, k_pick)
        chosen = jnp.take_along_axis(samples.trajectories, pick[:, None, None, None], axis=1)[:, 0]
        groups = groups_from_samples(samples, rewards, grpo_cfg.k_prime) | {"occ": occ, "infl": infl, "goal": obs.goal}
        state = env.step(state, chosen)
        return state, groups, state.ended, state.finished

    return tick


class Collector:
    """Builds batched envs for a window of scenes and collects episodes into a buffer.

    With ``pool`` (every scene spec the windows draw from) all windows are padded to one
    size, so the jitted tick compiles once for the whole run rather than once per window.
    """

    def __init__(self, policy_cfg: PolicyConfig, cfg: CollectConfig, reward_cfg: reward.RewardConfig,
                 grpo_cfg: GRPOConfig, pool: tuple[str, ...] | None = None):
        from jaxnav.envs import pool_sizes
        self.policy_cfg, self.cfg, self.reward_cfg, self.grpo_cfg = policy_cfg, cfg, reward_cfg, grpo_cfg
        self.sizes = None if pool is None else pool_sizes(tuple(pool), cfg.episodes_per_scene)
        self._ticks = {}  # padded scene sizes -> (jitted reset, jitted tick)

    def _env(self, scenes: tuple[str, ...]):
        from jaxnav.envs import batched_env, env_scenes
        scene_batch, pools, template = env_scenes(scenes, self.cfg.num_envs, self.cfg.episodes_per_scene, self.sizes)
        if template.sizes not in self._ticks:
            env = batched_env(template, self.cfg.max_episode_time)
            tick = make_tick(self.policy_cfg, self.cfg, self.reward_cfg, self.grpo_cfg, env)
            self._ticks[template.sizes] = (jax.jit(env.reset), tick)
        return (*self._ticks[template.sizes], scene_batch, pools)

    def collect(self, params, scenes: tuple[str, ...], buffer, key, desc: str = "collect") -> dict:
        """Run until ``cfg.episodes`` episodes finish; returns collection statistics."""
        cfg = self.cfg
        reset, tick, scene_batch, pools = self._env(tuple(scenes))
        # Params and env state committed to one device: a mix (mesh-replicated or committed
        # params, uncommitted state) makes the tick's outputs placed unlike its first inputs,
        # and its second call compile again.
        device = jax.devices()[0]
        params = jax.device_put(params, device)
        k_reset, k_ticks = jax.random.split(key)
        state = jax.device_put(reset(jax.random.split(k_reset, cfg.num_envs), scene_batch, pools), device)
        episode_ids = np.arange(cfg.num_envs)
        next_id, finished, reward_sum, groups_stored, t0 = cfg.num_envs, [], 0.0, 0, time.perf_counter()
        with tqdm(total=cfg.episodes, desc=desc, leave=False) as bar:
            for t in range(cfg.max_ticks):
                state, groups, ended, info = tick(params, state, jax.random.fold_in(k_ticks, t))
                if t % cfg.store_every == 0:
                    groups = jax.device_get(groups)
                    buffer.add_batch(groups, episode_ids.copy())
                    reward_sum += float(groups["rewards"].mean()) * cfg.num_envs
                    groups_stored += cfg.num_envs
                ended = np.asarray(ended)
                for i in np.flatnonzero(ended):
                    finished.append({k: float(np.asarray(v)[i]) for k, v in info.items()})
                    episode_ids[i], next_id = next_id, next_id + 1
                bar.update(min(int(ended.sum()), cfg.episodes - bar.n))
                if len(finished) >= cfg.episodes:
                    break
        buffer.flush()
        return summarize(finished[:cfg.episodes]) | {
            "mean_reward": reward_sum / max(groups_stored, 1), "groups": groups_stored, "ticks": t + 1,
            "collect_time_s": time.perf_counter() - t0}


def summarize(episodes: list[dict]) -> dict:
    """SR, SPL, collisions per episode and the fraction of episodes with a collision."""
    if not episodes:
        return {"episodes": 0}
    col = np.array([e["collisions"] for e in episodes])
    return {"episodes": len(episodes),
            "success_rate": float(np.mean([e["success"] for e in episodes])),
            "spl": float(np.mean([e["spl"] for e in episodes])),
            "collisions_per_episode": float(col.mean()),
            "collision_episode_fraction": float((col > 0).mean())}
