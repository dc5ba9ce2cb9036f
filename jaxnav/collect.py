"""Collection: the current policy drives batched MJX envs; every sampled group is scored.

One jitted tick: observations in NavDP's layout -> sampler (G candidates per env) -> the
depth-image reward of every candidate (scored, not executed) -> the executed candidate
(NavDP's critic pick by default) -> env step with auto-reset. The host loop stores every
``store_every``-th tick's groups in the buffer, keyed by episode, until enough episodes
have finished; episodes are closed in the buffer as they end, and those still running at the
end are dropped, so the buffer holds the latest ``capacity_episodes`` finished ones. A
collection can stop at a deadline and go on later exactly where it stopped (`Progress`,
`save_progress`, `load_progress`).
"""
from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from jaxnav import reward, sampler
from jaxnav.config import PolicyConfig
from jaxnav.fileio import atomic_write
from jaxnav.grpo import GRPOConfig
from jaxnav.runlog import DeadlineReached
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
    return policy_inputs(obs.rgb, obs.depth, obs.goal, cfg)


def policy_inputs(rgb, depth, goal, cfg: PolicyConfig) -> sampler.Observation:
    """RGB frames (B, T, 224, 224, 3) in [0, 1], depth (B, 224, 224, 1) and goal (B, 3) in NavDP's
    layout -> the policy's input size and memory."""
    images = rgb[:, -cfg.memory_size:]
    s = cfg.image_size
    if images.shape[-2] != s:
        images = jax.image.resize(images, (*images.shape[:2], s, s, 3), "linear")
        depth = jax.image.resize(depth, (depth.shape[0], s, s, 1), "linear")
    return sampler.Observation(images=images, depth=depth, goal=goal)


def choose(samples: sampler.Samples, rewards, rule: str, key) -> jax.Array:
    """Index [B] of the executed candidate."""
    if rule == "critic":
        return samples.best
    if rule == "reward":
        return jnp.argmax(rewards, axis=-1)
    if rule == "random":
        return jax.random.randint(key, samples.best.shape, 0, samples.critic.shape[-1])
    raise ValueError(f"executed must be one of {EXECUTED}, got {rule!r}")


def candidate_rewards(samples: sampler.Samples, obs, reward_cfg: reward.RewardConfig):
    """(rewards [B, G], occupancy grids, inflated grids) of a tick's candidates, from its depth images."""
    traj_xy = jnp.cumsum(samples.actions / 4.0, axis=-2)[..., :2]  # before the short-trajectory rule
    occ, infl = jax.vmap(lambda d: reward.occupancy_grids(d, reward_cfg))(obs.depth)
    terms = jax.vmap(lambda t, goal, o, i: reward.reward_terms(t, goal, o, i, reward_cfg))(traj_xy, obs.target, occ, infl)
    return reward.total(terms), occ, infl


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
        rewards, occ, infl = candidate_rewards(samples, obs, reward_cfg)
        pick = choose(samples, rewards, cfg.executed, k_pick)
        chosen = jnp.take_along_axis(samples.trajectories, pick[:, None, None, None], axis=1)[:, 0]
        groups = groups_from_samples(samples, rewards, grpo_cfg.k_prime) | {"occ": occ, "infl": infl, "target": obs.target}
        state = env.step(state, chosen)
        return state, groups, state.ended, state.finished

    return tick


# (configs, padded scene sizes) -> (env, jitted reset, jitted tick): collectors of one process (a
# resumed run, another trainer) share them instead of tracing and compiling them again
_PROGRAMS: dict = {}


def program_fields(cfg: CollectConfig) -> tuple:
    """The collection settings the reset and tick programs depend on (not the loop's bounds)."""
    return cfg.num_envs, cfg.max_episode_time, cfg.executed, cfg.precision, cfg.episodes_per_scene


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

    def programs(self, scenes: tuple[str, ...]):
        """``(env, reset, tick, scene_batch, pools)`` of a window: the batched env, its jitted reset
        and tick (shared by the process's collectors), and the window's scenes and episode pools."""
        from jaxnav.envs import batched_env, env_scenes
        scene_batch, pools, template = env_scenes(scenes, self.cfg.num_envs, self.cfg.episodes_per_scene, self.sizes)
        key = (self.policy_cfg, program_fields(self.cfg), self.reward_cfg, self.grpo_cfg, template.sizes)
        if key not in _PROGRAMS:
            env = batched_env(template, self.cfg.max_episode_time)
            _PROGRAMS[key] = (env, jax.jit(env.reset), make_tick(self.policy_cfg, self.cfg, self.reward_cfg, self.grpo_cfg, env))
        return (*_PROGRAMS[key], scene_batch, pools)

    def collect(self, params, scenes: tuple[str, ...], buffer, key, desc: str = "collect",
                start: Progress | None = None, snapshot: Callable[[Progress], None] | None = None,
                snapshot_s: float = 60.0, stop: Callable[[], bool] | None = None, overlap: bool = True) -> dict:
        """Run until ``cfg.episodes`` episodes finish; returns collection statistics.

        ``start`` continues a stopped collection (same params, scenes and key; ``buffer`` loaded
        with the state it was snapshotted with). ``snapshot(progress)`` is called every
        ``snapshot_s`` seconds; when ``stop()`` turns true after a tick, a last snapshot is taken
        and `DeadlineReached` raised. With ``overlap`` each tick is dispatched before the host
        stores the previous one's groups (the device runs on meanwhile; the last dispatched tick
        of a collection is waited for and discarded); the groups, statistics and snapshots are those of
        ``overlap=False``, which waits for each tick's storing (the benchmark's baseline)."""
        cfg = self.cfg
        _, reset, tick, scene_batch, pools = self.programs(tuple(scenes))
        # Params and env state committed to one device: a mix (mesh-replicated or committed
        # params, uncommitted state) makes the tick's outputs placed unlike its first inputs,
        # and its second call compile again.
        device = jax.devices()[0]
        params = jax.device_put(params, device)
        k_reset, k_ticks = jax.random.split(key)
        fresh = reset(jax.random.split(k_reset, cfg.num_envs), scene_batch, pools)
        p = start or Progress(0, fresh, np.arange(cfg.num_envs), cfg.num_envs, [], 0.0, 0, 0.0)
        state = jax.device_put(restore_tree(fresh, p.state) if start else fresh, device)
        t0 = last_snapshot = time.perf_counter()
        with tqdm(total=cfg.episodes, initial=min(len(p.finished), cfg.episodes), desc=desc, leave=False) as bar:
            run = lambda t, s: tick(params, s, jax.random.fold_in(k_ticks, t))
            ahead = None  # tick p.t's outputs, dispatched during tick p.t - 1's storing
            while p.t < cfg.max_ticks and len(p.finished) < cfg.episodes:
                state, groups, ended, info = ahead if ahead is not None else run(p.t, state)
                ahead = run(p.t + 1, state) if overlap and p.t + 1 < cfg.max_ticks else None
                if p.t % cfg.store_every == 0:
                    groups = jax.device_get(groups)
                    if not np.isfinite(groups["rewards"]).all():
                        raise NonFiniteRewards(f"non-finite candidate rewards at tick {p.t}")
                    buffer.add_batch(groups, p.episode_ids.copy())
                    p.reward_sum += float(groups["rewards"].mean()) * cfg.num_envs
                    p.groups_stored += cfg.num_envs
                ended = np.asarray(ended)
                buffer.close(p.episode_ids[ended])
                for i in np.flatnonzero(ended):
                    p.finished.append({k: float(np.asarray(v)[i]) for k, v in info.items()})
                    p.episode_ids[i], p.next_id = p.next_id, p.next_id + 1
                p.t += 1
                bar.update(min(int(ended.sum()), cfg.episodes - bar.n))
                if len(p.finished) >= cfg.episodes:
                    break
                now = time.perf_counter()
                halt = stop is not None and stop()
                if snapshot is not None and (halt or now - last_snapshot >= snapshot_s):
                    snapshot(p.with_state(state, p.seconds + now - t0))
                    last_snapshot = now
                if halt:
                    raise DeadlineReached(f"collection stopped after {p.t} ticks, {len(p.finished)} episodes")
            jax.block_until_ready(ahead)  # the discarded tick: its time is this collection's
        if len(p.finished) >= cfg.episodes:
            buffer.discard_open()  # the episodes still running: the buffer keeps finished ones only
        else:
            tqdm.write(f"{desc}: max_ticks ({cfg.max_ticks}) reached with {len(p.finished)} of {cfg.episodes} episodes "
                       "finished; the update uses the groups stored so far, the unfinished episodes' included")
        buffer.flush()
        return summarize(p.finished[:cfg.episodes]) | {
            "mean_reward": p.reward_sum / max(p.groups_stored, 1), "groups_collected": p.groups_stored,
            "groups": len(buffer), "ticks": p.t, "collect_time_s": p.seconds + time.perf_counter() - t0}


@dataclass
class Progress:
    """Where a collection stands after ``t`` ticks: enough to go on exactly."""
    t: int
    state: object  # the env state (a pytree; after `load_progress`, its leaves)
    episode_ids: np.ndarray  # [num_envs] the episode each env is running
    next_id: int
    finished: list[dict]  # the finished episodes' statistics
    reward_sum: float
    groups_stored: int
    seconds: float  # collection time so far

    def with_state(self, state, seconds: float) -> Progress:
        return Progress(self.t, state, self.episode_ids.copy(), self.next_id, list(self.finished),
                        self.reward_sum, self.groups_stored, seconds)


def _is_key(x) -> bool:
    return jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


class NonFiniteRewards(FloatingPointError):
    """A stored group's rewards hold NaN or inf; raised at the tick, before the group is stored."""


class SnapshotMismatch(ValueError):
    """A saved collection state that does not fit this env (e.g. saved by other code)."""


def restore_tree(template, leaves):
    """``template``'s pytree with ``leaves`` (numpy, PRNG keys as key data) put back in."""
    flat, treedef = jax.tree.flatten(template)
    if len(leaves) != len(flat):
        raise SnapshotMismatch(f"saved collection state has {len(leaves)} arrays, this env's has {len(flat)}")
    out = []
    for i, (t, x) in enumerate(zip(flat, leaves)):
        x = jax.random.wrap_key_data(x, impl=jax.random.key_impl(t)) if _is_key(t) else x
        if x.shape != t.shape or x.dtype != t.dtype:
            raise SnapshotMismatch(f"saved collection state array {i}: {x.dtype}{x.shape}, expected {t.dtype}{t.shape}")
        out.append(x)
    return jax.tree.unflatten(treedef, out)


def save_progress(directory, iteration: int, progress: Progress | None, buffer_state: dict,
                  stats: dict | None = None) -> None:
    """Atomically records a collection in progress (``progress``) or finished (``stats``) with the
    buffer snapshot it goes with; the state file named by the previous record is deleted last."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    record = {"iteration": iteration, "buffer": buffer_state, "stats": stats, "progress": None}
    if progress is not None:
        name = f"state_{progress.t:08d}.npz"
        leaves = [jax.random.key_data(x) if _is_key(x) else x for x in jax.tree.leaves(progress.state)]
        atomic_write(directory / name, lambda f: np.savez(f, *jax.device_get(leaves)))
        record["progress"] = asdict(progress.with_state(name, progress.seconds)) | {
            "episode_ids": progress.episode_ids.tolist()}
    atomic_write(directory / "progress.json", lambda f: f.write(json.dumps(record).encode()))
    keep = record["progress"] and record["progress"]["state"]
    for old in directory.glob("state_*.npz"):
        if old.name != keep:
            old.unlink()


def load_progress(directory, iteration: int | None = None) -> dict | None:
    """The record `save_progress` wrote last (``progress`` a `Progress` whose state is the saved
    leaves), or None (also when it is of another iteration than ``iteration``, if given)."""
    path = Path(directory) / "progress.json"
    if not path.exists():
        return None
    record = json.loads(path.read_text())
    if iteration is not None and record["iteration"] != iteration:
        return None
    if record["progress"] is not None:
        p = dict(record["progress"])
        with np.load(Path(directory) / p["state"]) as z:
            p["state"] = [z[f"arr_{i}"] for i in range(len(z.files))]
        p["episode_ids"] = np.asarray(p["episode_ids"], np.int64)
        record["progress"] = Progress(**p)
    return record


def clear_progress(directory) -> None:
    for path in Path(directory).glob("*"):
        path.unlink()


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
