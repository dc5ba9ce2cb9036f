"""NavDP-style imitation pretraining: expert data on disk, epsilon + privileged-critic losses.

Data (``collect_expert``): batched PointGoal envs driven by the geodesic expert; every
tick stores each running env's observation and the expert's 24-waypoint trajectory (the
label) in ``shard_XXXXX.npz`` (written atomically), and ``grids.npz`` holds every scene's
occupancy grid and clearance field for the critic's labels.

Shard fields (N samples): ``frame`` [N, S, S, 3] uint8, the sample's current RGB frame,
``history`` [N, M] int64, the dataset-wide sample indices whose frames make its M-frame
memory (oldest first, the sample itself last, -1 where the episode had not begun: NavDP's
zero padding), so each frame is stored once rather than M times; ``depth``
[N, S, S, 1] metres, ``goal`` [N, 3] (x, y, 1) robot frame, ``trajectory`` [N, 24, 3]
(cumulative robot-frame waypoints), ``pose`` [N, 3] world (x, y, yaw), ``target`` [N, 2]
world goal, ``scene`` [N] index into ``grids.npz``'s ``specs``.

Losses (B samples, T = 24 waypoints, A = 3):
  epsilon: t ~ U{0..K-1}, x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) eps, MSE(eps_theta, eps),
    x0 = ``trajectory_to_actions`` of the expert trajectory, the decoder conditioned on
    [time, goal x3, memory] as in ``jaxnav.sampler``.
  critic: MSE of NavDP's critic on the expert actions and on perturbed ones
    (clip(x0 + scale * N(0, 1), -1, 1), the third channel left at the expert's 0) against
    ``critic_label`` from the true grid, along the path swept from the robot (``swept``).
"""
from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import scipy.ndimage as ndi
from flax import struct
from tqdm.auto import tqdm

from jaxnav import diffusion, sampler
from jaxnav.collect import policy_inputs
from jaxnav.config import PolicyConfig, policy_from_dict, to_dict
from jaxnav.envs import env_scenes, load_scene
from jaxnav.fileio import atomic_write, atomic_write_json, directory_lock
from jaxnav.model.navdp import NavDP, init_params
from jaxnav.runlog import Checkpoints, MetricsLog, plot_metrics
from mjx_envs import expert, task, wrappers
from mjx_envs.scene.grid import occupancy

ROBOT_RADIUS = 0.3  # m
BODY_HALF_WIDTH = 0.25  # m: the Dingo's half-width, the critic's collision distance
PLOT_KEYS = ["loss", "eps_loss", "critic_loss", "grad_norm"]


# -- data --------------------------------------------------------------------------------
def _atomic_savez(path: Path, **arrays) -> None:
    atomic_write(path, lambda f: np.savez(f, **arrays))


def scene_grids(specs) -> dict:
    """Occupancy [S, NX, NY] (padded occupied), clearance [S, NX, NY] m, origin [S, 2], resolution."""
    grids = expert.stack_grids([occupancy(load_scene(s, 1)[0]) for s in specs])
    res = float(grids.resolution)
    clearance = np.stack([ndi.distance_transform_edt(~o) * res for o in grids.occupied]).astype(np.float32)
    return {"specs": np.asarray(specs), "occupied": grids.occupied, "clearance": clearance,
            "origin": grids.origin.astype(np.float32), "resolution": np.float32(res)}


def _episode(pools, index):
    """Episode ``index[i]`` (mod pool size) of every env's pool."""
    n, e = pools.geodesic.shape
    return jax.tree.map(lambda x: x[np.arange(n), np.asarray(index) % e], pools)


def _make_tick(venv, image_size: int):
    @jax.jit
    def tick(states, plans):
        obs = states.obs
        frame, depth = obs.frames[:, -1], obs.depth  # the current frame; older ones are earlier samples'
        if frame.shape[-2] != image_size:
            n = frame.shape[0]
            frame = jnp.round(jax.image.resize(frame / 255.0, (n, image_size, image_size, 3), "linear") * 255)
            frame = jnp.clip(frame, 0, 255).astype(jnp.uint8)
            depth = jax.image.resize(depth, (n, image_size, image_size, 1), "linear")
        traj = jax.vmap(expert.act)(plans, states.pose)
        record = {"frame": frame, "depth": depth, "goal": obs.goal, "trajectory": traj, "pose": states.pose,
                  "target": states.episode.goal, "valid": ~states.done}
        return venv.step(states, traj), record

    return tick


class _FrameHistory:
    """Per env, the dataset indices of its episode's latest ``memory`` samples (its frame queue)."""

    def __init__(self, n_envs: int, memory: int):
        self.ids = np.full((n_envs, memory), -1, np.int64)
        self.next = 0

    def add(self, valid) -> np.ndarray:
        """Indices for this tick's valid samples (env order); returns their histories [n_valid, M]."""
        envs = np.flatnonzero(valid)
        self.ids[envs] = np.concatenate([self.ids[envs, 1:], self.next + np.arange(len(envs))[:, None]], 1)
        self.next += len(envs)
        return self.ids[envs].copy()

    def restart(self, done) -> None:
        self.ids[np.asarray(done)] = -1


def _write_shard(out_dir: Path, index: int, records: list[dict], scene_of_env) -> int:
    valid = np.concatenate([r["valid"] for r in records])
    data = {k: np.concatenate([r[k] for r in records])[valid] for k in records[0] if k != "valid"}
    data["scene"] = np.tile(scene_of_env, len(records))[valid].astype(np.int32)
    _atomic_savez(out_dir / f"shard_{index:05d}.npz", **data)
    return int(valid.sum())


def _tree_arrays(tree) -> list[np.ndarray]:
    """The leaves of ``tree`` as numpy arrays (PRNG keys as their key data)."""
    is_key = lambda x: jnp.issubdtype(x.dtype, jax.dtypes.prng_key)
    return [np.asarray(jax.random.key_data(x) if is_key(x) else x) for x in jax.tree.leaves(tree)]


def _tree_from_arrays(like, arrays):
    """``like`` with its leaves replaced by ``arrays`` (from `_tree_arrays` of a tree of its structure)."""
    leaves, treedef = jax.tree.flatten(like)
    if len(arrays) != len(leaves):
        raise ValueError(f"saved collection state has {len(arrays)} arrays, the envs {len(leaves)}")

    def restore(x, a):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(jnp.asarray(a), impl=jax.random.key_impl(x))
        if a.shape != x.shape:
            raise ValueError(f"saved collection state has an array of shape {a.shape}, the envs {x.shape}")
        return jnp.asarray(a, x.dtype)

    return jax.tree.unflatten(treedef, [restore(x, a) for x, a in zip(leaves, arrays)])


def _save_progress(out_dir: Path, settings: dict, progress: dict, envs) -> None:
    """After a shard: everything the loop needs to go on (atomic, so a kill leaves the last one)."""
    arrays = {f"env_{i:04d}": a for i, a in enumerate(_tree_arrays(envs))}
    _atomic_savez(out_dir / "progress.npz", settings=np.asarray(json.dumps(settings)),
                  **{f"progress_{k}": np.asarray(v) for k, v in progress.items()}, **arrays)


def _load_progress(out_dir: Path, settings: dict, envs_like):
    """(progress, envs) of an unfinished collection with these settings, else None."""
    path = out_dir / "progress.npz"
    if not path.exists():
        return None
    with np.load(path) as z:
        saved = json.loads(str(z["settings"]))
        if saved != settings:
            diff = sorted(k for k in settings if saved.get(k) != settings[k])
            raise ValueError(f"{out_dir} holds an unfinished collection with other settings ({', '.join(diff)}); "
                             "collect into another directory or delete it")
        progress = {k[len("progress_"):]: z[k] for k in z.files if k.startswith("progress_")}
        envs = _tree_from_arrays(envs_like, [z[k] for k in sorted(f for f in z.files if f.startswith("env_"))])
    return progress, envs


def collect_expert(specs, n_envs: int, ticks: int, out_dir, *, image_size: int = 224, memory: int = 8,
                   episodes_per_scene: int = 4, max_time: float = 120.0, shard_ticks: int = 50,
                   seed: int = 0) -> dict:
    """Drive ``n_envs`` envs (env i in ``specs[i % len(specs)]``) for ``ticks`` ticks with the expert.

    The envs sharing a scene start at different episodes of its pool (the c-th copy at episode
    c) and step through it c copies apart on restart (with a new plan), so no two of them record
    the same stream unless there are more copies than episodes. After every shard the loop's
    state goes to ``progress.npz``: a killed collection, called again with the same settings,
    goes on from its last shard and writes what an uninterrupted one would. Returns {"samples",
    "shards", "restarts", ...}. ``out_dir`` is locked meanwhile (`directory_lock`).
    """
    with directory_lock(out_dir, "expert collection"):
        return _collect_expert(tuple(specs), n_envs, ticks, Path(out_dir), image_size=image_size, memory=memory,
                               episodes_per_scene=episodes_per_scene, max_time=max_time,
                               shard_ticks=shard_ticks, seed=seed)


def _collect_expert(specs: tuple, n_envs: int, ticks: int, out_dir: Path, *, image_size: int, memory: int,
                    episodes_per_scene: int, max_time: float, shard_ticks: int, seed: int) -> dict:
    if (out_dir / "collect.json").exists():
        raise FileExistsError(f"{out_dir} already holds a finished collection; collect into another directory")
    settings = {"specs": list(specs), "n_envs": n_envs, "ticks": ticks, "image_size": image_size, "memory": memory,
                "episodes_per_scene": episodes_per_scene, "max_time": max_time, "shard_ticks": shard_ticks,
                "seed": seed}
    out_dir.mkdir(parents=True, exist_ok=True)
    scenes, pools, template = env_scenes(specs, n_envs, episodes_per_scene)
    scene_of_env = np.arange(n_envs) % len(specs)
    env_grids = expert.stack_grids([occupancy(load_scene(specs[j], 1)[0]) for j in scene_of_env])
    venv = wrappers.VmapWrapper(task.PointGoal(template, task.PointGoalConfig(max_time=max_time, memory=memory)))
    reset = jax.jit(venv.reset)
    tick = _make_tick(venv, image_size)
    copies = -(-n_envs // len(specs))  # envs per scene (at most)
    key = jax.random.key(seed)

    def start(counter, states, plans, done):
        eps = _episode(pools, counter)
        fresh = reset(jax.random.split(jax.random.fold_in(key, int(counter.sum())), n_envs), scenes, eps)
        fresh_plans = expert.plan_grid(env_grids, eps.goal)
        if states is None:
            return fresh, fresh_plans
        pick = lambda f, o: jnp.where(jnp.reshape(done, done.shape + (1,) * (f.ndim - 1)), f, o)
        return jax.tree.map(pick, fresh, states), jax.tree.map(pick, fresh_plans, plans)

    t0 = time.perf_counter()
    counter = np.arange(n_envs, dtype=np.int64) // len(specs)
    states, plans = start(counter, None, None, None)
    history = _FrameHistory(n_envs, memory)
    progress = {"tick": 0, "samples": 0, "shards": 0, "restarts": 0, "seconds": 0.0}
    resumed = _load_progress(out_dir, settings, (states, plans))
    if resumed is None:
        _atomic_savez(out_dir / "grids.npz", **scene_grids(specs))
    else:
        progress, (states, plans) = resumed
        counter, history.ids = progress["counter"].copy(), progress["history_ids"].copy()
        history.next = int(progress["history_next"])
    first, samples, shards, restarts = (int(progress[k]) for k in ("tick", "samples", "shards", "restarts"))
    earlier_s = float(progress["seconds"])
    for stale in sorted(out_dir.glob("shard_*.npz")):  # written after the last saved progress: indices would mix
        if int(stale.stem.split("_")[1]) >= shards:
            stale.unlink()
    records = []
    for t in tqdm(range(first, ticks), desc="collect expert", initial=first, total=ticks):
        states, rec = tick(states, plans)
        rec = jax.device_get(rec)
        rec["history"] = np.full((n_envs, memory), -1, np.int64)
        rec["history"][rec["valid"]] = history.add(rec["valid"])
        records.append(rec)
        shard_done = len(records) == shard_ticks or t == ticks - 1
        if shard_done:
            samples += _write_shard(out_dir, shards, records, scene_of_env)
            shards, records = shards + 1, []
        done = np.asarray(states.done)
        if done.any() and t < ticks - 1:
            counter += copies * done
            restarts += int(done.sum())
            history.restart(done)
            states, plans = start(counter, states, plans, jnp.asarray(done))
        if shard_done and t < ticks - 1:
            _save_progress(out_dir, settings, {
                "tick": t + 1, "samples": samples, "shards": shards, "restarts": restarts, "counter": counter,
                "history_ids": history.ids, "history_next": history.next,
                "seconds": earlier_s + time.perf_counter() - t0}, (states, plans))
    info = {"samples": samples, "shards": shards, "restarts": restarts, **settings, "resumed_at_tick": first,
            "seconds": round(earlier_s + time.perf_counter() - t0, 1), "device": jax.devices()[0].device_kind}
    atomic_write_json(out_dir / "collect.json", info)  # collect.json marks the collection finished
    (out_dir / "progress.npz").unlink(missing_ok=True)
    return info


def load_dataset(data_dir) -> tuple[dict, dict]:
    """All shards concatenated (host NumPy) and the grids."""
    data_dir = Path(data_dir)
    paths = sorted(data_dir.glob("shard_*.npz"))
    if not paths:
        raise FileNotFoundError(f"no shard_*.npz in {data_dir}")
    for p in paths:
        with np.load(p) as shard:
            if "history" not in shard.files:
                raise ValueError(f"{p} has fields {sorted(shard.files)}: an old-format shard (whole frame "
                                 "queues); collect the data again with this version")
    sizes = [len(np.load(p)["scene"]) for p in paths]
    data, start = None, 0
    for p, n in zip(paths, sizes):  # filled shard by shard: peak memory is the dataset plus one shard
        with np.load(p) as shard:
            if data is None:
                data = {k: np.empty((sum(sizes), *shard[k].shape[1:]), shard[k].dtype) for k in shard.files}
            for k in shard.files:
                data[k][start:start + n] = shard[k]
        start += n
    hist = data["history"]
    if not (np.array_equal(hist[:, -1], np.arange(len(hist))) and hist.max() < len(hist)):
        raise ValueError(f"the shards in {data_dir} are not one collection: frame histories do not match their indices")
    return data, dict(np.load(data_dir / "grids.npz"))


# -- losses ------------------------------------------------------------------------------
def trajectory_to_actions(traj):
    """Cumulative waypoints [..., T, A] -> NavDP actions 4 * diff (from 0), clipped to [-1, 1]."""
    prev = jnp.concatenate([jnp.zeros_like(traj[..., :1, :]), traj[..., :-1, :]], axis=-2)
    return jnp.clip(4.0 * (traj - prev), -1.0, 1.0)


def actions_to_trajectory(actions):
    """NavDP's cumsum(actions / 4) over the waypoint axis [..., T, A]."""
    return jnp.cumsum(actions / 4.0, axis=-2)


def noised(x0, t, noise, alphas_cumprod):
    """x_t = sqrt(abar_t) x0 + sqrt(1 - abar_t) noise; x0, noise [B, T, A], t [B] int."""
    abar = alphas_cumprod[t][:, None, None]
    return jnp.sqrt(abar) * x0 + jnp.sqrt(1.0 - abar) * noise


def epsilon_loss(eps_fn, x0, t, noise, alphas_cumprod):
    """MSE(eps_fn(x_t, t), noise) over all of [B, T, A]; ``eps_fn(x_t [B, T, A], t [B]) -> [B, T, A]``."""
    pred = eps_fn(noised(x0, t, noise, alphas_cumprod), t)
    return jnp.mean(jnp.square(pred.astype(jnp.float32) - noise))


def to_world(traj, pose):
    """Robot-frame waypoints [..., T, >=2] at poses [..., 3] -> world (x, y) [..., T, 2]."""
    c, s = jnp.cos(pose[..., 2])[..., None], jnp.sin(pose[..., 2])[..., None]
    x, y = traj[..., 0], traj[..., 1]
    return jnp.stack([c * x - s * y, s * x + c * y], -1) + pose[..., None, :2]


def in_place(traj):
    """A trajectory [T, >=2] with no forward component (x = 0 throughout: the expert's turn-in-place
    command, a 1 m line to the side the tracker turns toward, or its stop) as the robot's own
    position: the robot turns or stands there, it does not drive the line."""
    return jnp.where(jnp.all(jnp.abs(traj[:, 0]) < 1e-6), jnp.zeros_like(traj), traj)


def swept(xy, start, samples: int):
    """Points along the path start -> xy[0] -> ... -> xy[-1] ([T, 2] world, start [2]):
    ``start`` and ``samples`` evenly spaced points on each segment, its end included ->
    [1 + T * samples, 2]; samples = 0 returns the waypoints alone (the shipped navdp_small's label)."""
    if samples == 0:
        return xy
    ends = jnp.concatenate([start[None], xy])
    f = jnp.arange(1, samples + 1, dtype=xy.dtype)[None, :, None] / samples
    seg = ends[:-1, None] + f * (ends[1:] - ends[:-1])[:, None]
    return jnp.concatenate([start[None], seg.reshape(-1, 2)])


def critic_label(xy, occupied, clearance, origin, resolution, radius: float = ROBOT_RADIUS,
                 clearance_weight: float = 1.0, collision_penalty: float = 1.0,
                 collision_radius: float = BODY_HALF_WIDTH):
    """Privileged critic target of world points xy [P, 2] (``swept``) on one grid ([NX, NY]) -> scalar.

    label = -(clearance_weight * max(0, radius - c_min) / radius + collision_penalty * hit),
    c_min = the smallest clearance (distance to the nearest occupied cell's centre, m) at the
    points' cells, hit = 1 when c_min <= collision_radius: the body would touch an obstacle
    there. Occupied cells have clearance 0, so collision_radius = 0 counts only points inside
    an occupied cell (the label the shipped navdp_small was trained on). In [-(w_c + w_p), 0].
    """
    ij = jnp.clip(jnp.floor((xy - origin) / resolution).astype(jnp.int32), 0, jnp.asarray(occupied.shape) - 1)
    c_min = clearance[ij[:, 0], ij[:, 1]].min()
    hit = (c_min <= collision_radius) | occupied[ij[:, 0], ij[:, 1]].any()
    return -(clearance_weight * jnp.maximum(radius - c_min, 0.0) / radius + collision_penalty * hit)


# -- training ----------------------------------------------------------------------------
@dataclass(frozen=True)
class PretrainConfig:
    lr: float = 1e-4
    weight_decay: float = 1e-4
    warmup: int = 500
    grad_clip: float = 1.0
    batch: int = 64
    steps: int = 20_000
    critic_weight: float = 0.5
    perturb_scale: float = 0.5  # std of the noise added to the expert actions for the critic
    clearance_weight: float = 1.0
    collision_penalty: float = 1.0
    collision_radius: float = BODY_HALF_WIDTH  # critic_label; 0 = the shipped navdp_small's label
    turns_in_place: bool = True  # in_place before labelling; False = the shipped navdp_small's label
    path_samples: int = 16  # critic label points per segment, from the robot on (swept); 0 = the shipped label
    train_encoders: bool = True  # False: rgbd/goal encoders stay at their initial values
    precision: str = "float32"  # sampler.PRECISIONS
    seed: int = 0
    ckpt_every: int = 500
    log_every: int = 50

    def replace(self, **kw) -> "PretrainConfig":
        return dataclasses.replace(self, **kw)


# the critic label of the shipped navdp_small (2026-12-16), which its recorded config predates
SHIPPED_LABEL = {"collision_radius": 0.0, "turns_in_place": False, "path_samples": 0}


def recorded_config(pretrain: dict) -> PretrainConfig:
    """The PretrainConfig a run recorded (``run.json`` / ``training.json`` "pretrain"); label
    fields added after the run take the values that were its behaviour (``SHIPPED_LABEL``)."""
    return PretrainConfig(**(SHIPPED_LABEL | pretrain))


def tiny() -> PretrainConfig:
    return PretrainConfig(lr=1e-3, warmup=0, batch=4, steps=4, ckpt_every=2, log_every=1)


def small() -> PretrainConfig:
    return PretrainConfig(lr=3e-4, warmup=300, batch=64, steps=6000, ckpt_every=500, log_every=50)


PRETRAIN_PRESETS = {"tiny": tiny, "small": small}
ENCODERS = ("rgbd_encoder", "point_encoder", "pixel_encoder", "image_encoder")


@struct.dataclass
class PretrainState:
    step: jax.Array
    params: dict
    opt_state: optax.OptState


def make_optimizer(pcfg: PretrainConfig) -> optax.GradientTransformation:
    lr = optax.linear_schedule(0.0, pcfg.lr, pcfg.warmup) if pcfg.warmup else pcfg.lr
    opt = optax.chain(optax.clip_by_global_norm(pcfg.grad_clip), optax.adamw(lr, weight_decay=pcfg.weight_decay))
    if pcfg.train_encoders:
        return opt
    label = lambda params: {k: "frozen" if k in ENCODERS else "train" for k in params}
    return optax.multi_transform({"train": opt, "frozen": optax.set_to_zero()}, label)


def create_state(params, pcfg: PretrainConfig) -> PretrainState:
    return PretrainState(step=jnp.int32(0), params=params, opt_state=make_optimizer(pcfg).init(params))


def _observation(batch, cfg: PolicyConfig) -> sampler.Observation:
    return policy_inputs(batch["frames"].astype(jnp.float32) / 255.0, batch["depth"], batch["goal"], cfg)


def device_grids(grids: dict) -> dict:
    """The arrays of ``scene_grids`` the critic labels need, on the device."""
    return {k: jnp.asarray(grids[k]) for k in ("occupied", "clearance", "origin", "resolution")}


def label_trajectories(pcfg: PretrainConfig, traj, pose, scene, grids):
    """``critic_label`` of robot-frame trajectories [B, C, T, A] at poses [B, 3] in scenes [B] -> [B, C]."""
    def one(tr, p, s):
        tr = in_place(tr) if pcfg.turns_in_place else tr
        return critic_label(swept(to_world(tr, p), p[:2], pcfg.path_samples), grids["occupied"][s],
                            grids["clearance"][s], grids["origin"][s], grids["resolution"], ROBOT_RADIUS,
                            pcfg.clearance_weight, pcfg.collision_penalty, pcfg.collision_radius)

    return jax.vmap(lambda trs, p, s: jax.vmap(lambda tr: one(tr, p, s))(trs))(traj, pose, scene)


def critic_candidates(pcfg: PretrainConfig, x0, batch, key, grids):
    """The critic's training pairs and their labels: the expert actions x0 [B, T, A] and a
    perturbation of them drawn from ``key`` -> (actions [B, 2, T, A], label [B, 2])."""
    noise = pcfg.perturb_scale * jax.random.normal(key, x0.shape)
    noise = noise.at[..., 2].set(0.0)  # the expert's third channel is 0: no expert-or-not shortcut
    cand = jnp.stack([x0, jnp.clip(x0 + noise, -1.0, 1.0)], axis=1)  # [B, 2, T, A]: expert, perturbed
    return cand, label_trajectories(pcfg, actions_to_trajectory(cand), batch["pose"], batch["scene"], grids)


def make_loss(cfg: PolicyConfig, pcfg: PretrainConfig):
    """``loss(params, batch, key, grids) -> (loss, metrics)``; ``grids`` from ``device_grids``."""
    dtype = sampler.PRECISIONS[pcfg.precision][0]
    model, sched = NavDP(cfg, dtype=dtype), diffusion.make_schedule(cfg.diffusion_steps)

    def loss(params, batch, key, grids):
        k_t, k_eps, k_pert = jax.random.split(key, 3)
        apply = lambda method, *a: model.apply({"params": params}, *a, method=method)
        memory, goal = sampler.encode(params, cfg, _observation(batch, cfg), "pointgoal", pcfg.precision)
        static = apply(NavDP.static_cond_kv, goal, memory)
        x0 = trajectory_to_actions(batch["trajectory"])
        b = x0.shape[0]

        def eps_fn(x_t, t):
            def one(x, skv, tt):
                return apply(NavDP.predict_noise, x[None], [(k[None], v[None]) for k, v in skv],
                             apply(NavDP.time_kv, tt))[0]
            return jax.vmap(one)(x_t, static, t)

        t = jax.random.randint(k_t, (b,), 0, cfg.diffusion_steps)
        eps_l = epsilon_loss(eps_fn, x0, t, jax.random.normal(k_eps, x0.shape), sched.alphas_cumprod)
        cand, target = critic_candidates(pcfg, x0, batch, k_pert, grids)
        value = sampler.score(params, cfg, cand, static, pcfg.precision)
        critic_l = jnp.mean(jnp.square(value - target))
        total = eps_l + pcfg.critic_weight * critic_l
        return total, {"loss": total, "eps_loss": eps_l, "critic_loss": critic_l,
                       "label_expert": target[:, 0].mean(), "label_perturbed": target[:, 1].mean(),
                       "critic_expert": value[:, 0].mean(), "critic_perturbed": value[:, 1].mean()}

    return loss


def static_kv(params, cfg: PolicyConfig, obs: sampler.Observation, precision: str = "float32"):
    """The decoder's conditioning keys and values of point-goal observations."""
    memory, goal = sampler.encode(params, cfg, obs, "pointgoal", precision)
    return NavDP(cfg, dtype=sampler.PRECISIONS[precision][0]).apply({"params": params}, goal, memory,
                                                                    method=NavDP.static_cond_kv)


def make_critic_check(cfg: PolicyConfig, pcfg: PretrainConfig, features: bool = False):
    """Jitted ``check(params, batch, key, grids) -> (critic, label)``, [B, 2] each (expert,
    perturbed): the pairs the loss of ``make_loss`` fits, with the same perturbation per key.
    features=True returns what ``critic_head`` reads ([B, 2, D]) in place of the critic."""
    head_input = sampler.critic_features if features else sampler.score

    @jax.jit
    def check(params, batch, key, grids):
        static = static_kv(params, cfg, _observation(batch, cfg), pcfg.precision)
        x0 = trajectory_to_actions(batch["trajectory"])
        cand, label = critic_candidates(pcfg, x0, batch, jax.random.split(key, 3)[2], grids)
        return head_input(params, cfg, cand, static, pcfg.precision), label

    return check


def make_train_step(cfg: PolicyConfig, pcfg: PretrainConfig, grids: dict):
    """Jitted ``step(state, batch, key) -> (state, metrics)`` (metrics before the update).

    ``grids`` (``scene_grids``) is a traced argument, not a constant baked into the program.
    """
    loss_fn, opt, dgrids = make_loss(cfg, pcfg), make_optimizer(pcfg), device_grids(grids)

    @jax.jit
    def jitted(state: PretrainState, batch: dict, key, g):
        with sampler.precision_scope(pcfg.precision):
            grads, metrics = jax.grad(loss_fn, has_aux=True)(state.params, batch, key, g)
        updates, opt_state = opt.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        metrics = metrics | {"grad_norm": optax.tree.norm(grads)}
        return PretrainState(state.step + 1, params, opt_state), metrics

    return lambda state, batch, key: jitted(state, batch, key, dgrids)


def memory_frames(data: dict, idx) -> np.ndarray:
    """The M-frame memory [len(idx), M, S, S, 3] uint8 of samples ``idx`` (zeros before an episode began)."""
    hist = data["history"][idx]
    frames = data["frame"][np.maximum(hist, 0)]
    frames[hist < 0] = 0
    return frames


def batch_at(data: dict, step: int, batch: int, seed: int) -> dict:
    """The batch of ``step``: indices drawn from (seed, step) alone, so a resumed run sees the same data."""
    idx = np.random.default_rng([seed, step]).integers(0, len(data["scene"]), batch)
    return {"frames": memory_frames(data, idx)} | {
        k: data[k][idx] for k in ("depth", "goal", "trajectory", "pose", "scene")}


def _tree(state: PretrainState) -> dict:
    return {"step": state.step, "params": state.params, "opt_state": state.opt_state}


def _changed(prefix: str, old: dict, new: dict, skip=()) -> list[str]:
    return [f"{prefix}.{k}" for k in sorted(old.keys() | new.keys()) if k not in skip and old.get(k) != new.get(k)]


def check_resumable(run_dir, cfg: PolicyConfig, pcfg: PretrainConfig, samples: int) -> None:
    """Refuse to resume a run made with other settings or data (``steps`` may grow: the schedule
    and the batches do not depend on it)."""
    path = Path(run_dir) / "run.json"
    if not path.exists():
        return
    run = json.loads(path.read_text())
    diff = _changed("pretrain", run["pretrain"], to_dict(pcfg), skip=("steps",))
    diff += _changed("policy_config", run["policy_config"], to_dict(cfg))
    diff += [] if run["samples"] == samples else [f"samples ({run['samples']} then, {samples} now)"]
    if diff:
        raise ValueError(f"cannot resume {run_dir}: it was made with other settings or data ({', '.join(diff)})")


def pretrain(cfg: PolicyConfig, pcfg: PretrainConfig, data_dir, run_dir, resume: bool = False,
             params=None, time_limit_s: float | None = None) -> PretrainState:
    """Train for ``pcfg.steps`` steps (from random init or ``params``); checkpoints, metrics.jsonl, loss.png.

    With ``time_limit_s`` the loop stops once that many seconds have passed since this call
    began, data loading and compilation included (checkpointing the step it reached), so a run
    can span time-limited device calls with ``resume=True``. ``run_dir`` is locked meanwhile.
    """
    deadline = None if time_limit_s is None else time.monotonic() + time_limit_s
    with directory_lock(run_dir, "pretraining run"):
        return _pretrain(cfg, pcfg, data_dir, Path(run_dir), resume, params, deadline)


def _pretrain(cfg: PolicyConfig, pcfg: PretrainConfig, data_dir, run_dir: Path, resume: bool, params,
              deadline: float | None) -> PretrainState:
    t0 = time.perf_counter()
    data, grids = load_dataset(data_dir)
    tqdm.write(f"loaded {len(data['scene'])} samples from {data_dir} in {time.perf_counter() - t0:.1f} s")
    key = jax.random.key(pcfg.seed)
    state = create_state(init_params(cfg, key) if params is None else params, pcfg)
    if resume:
        check_resumable(run_dir, cfg, pcfg, len(data["scene"]))
    ckpt, log = Checkpoints(run_dir), MetricsLog(run_dir, step_key="step")
    if resume and (restored := ckpt.restore(_tree(state))) is not None:
        tree = jax.device_get(restored[1])  # host arrays: the step program is the same as a fresh run's
        state = PretrainState(jnp.int32(tree["step"]), tree["params"], tree["opt_state"])
    start = int(state.step)
    log.truncate(lambda r: r.get("step", 0) <= start)
    earlier = log.read()
    elapsed0 = earlier[-1].get("elapsed_s", 0.0) if earlier else 0.0  # wall time of earlier calls

    atomic_write_json(run_dir / "run.json", {
        "pretrain": to_dict(pcfg), "policy_config": to_dict(cfg), "data_dir": str(data_dir),
        "samples": int(len(data["scene"])), "device": jax.devices()[0].device_kind, "jax": jax.__version__})
    step = make_train_step(cfg, pcfg, grids)
    t0 = time.perf_counter()
    for i in tqdm(range(start, pcfg.steps), desc="pretrain", initial=start, total=pcfg.steps):
        state, metrics = step(state, batch_at(data, i, pcfg.batch, pcfg.seed), jax.random.fold_in(key, i))
        if i == start:
            tqdm.write(f"first step (compilation included): {time.perf_counter() - t0:.1f} s")
        last = i + 1 == pcfg.steps or (deadline is not None and time.monotonic() > deadline)
        if (i + 1) % pcfg.log_every == 0 or last:
            log.write({"step": i + 1, "elapsed_s": round(elapsed0 + time.perf_counter() - t0, 1)}
                      | {k: float(v) for k, v in jax.device_get(metrics).items()})
        if (i + 1) % pcfg.ckpt_every == 0 or last:
            ckpt.save(i + 1, _tree(state), {"step": i + 1, "policy_config": to_dict(cfg)})
            plot_metrics(log.read(), PLOT_KEYS, run_dir / "loss.png", x="step")
        if last:
            break
    ckpt.close()
    log.close()
    return state


def export_policy(run_dir, out_dir, overwrite: bool = False) -> dict:
    """The latest parameters of a pretraining run as a converted directory (``load_policy`` reads it)."""
    from checkpoints_port.convert import save_converted

    run = json.loads((Path(run_dir) / "run.json").read_text())
    cfg, pcfg = policy_from_dict(run["policy_config"]), recorded_config(run["pretrain"])
    like = _tree(create_state(jax.eval_shape(lambda: init_params(cfg, jax.random.key(0))), pcfg))
    like = jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), like)
    ckpt = Checkpoints(run_dir, create=False)
    try:
        restored = ckpt.restore(like)
    finally:
        ckpt.close()
    if restored is None:
        raise FileNotFoundError(f"{run_dir} has no pretraining checkpoint")
    step, tree, _ = restored
    save_converted(out_dir, cfg, jax.device_get(tree["params"]), overwrite=overwrite)
    facts = training_facts(run_dir, run, int(step))
    atomic_write_json(Path(out_dir) / "training.json", facts)
    return {"step": int(step), "out": str(out_dir)}


def training_facts(run_dir, run: dict, step: int) -> dict:
    """What a model card states: data, config, steps, wall times, device, first/last losses."""
    path = Path(run_dir) / "metrics.jsonl"
    records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []
    window = lambda rs: {k: float(np.mean([r[k] for r in rs])) for k in PLOT_KEYS if rs and k in rs[0]}
    collect_info = Path(run["data_dir"]) / "collect.json"
    return {"step": step, "pretrain": run["pretrain"], "samples": run["samples"], "device": run.get("device"),
            "jax": run.get("jax"), "train_seconds": records[-1].get("elapsed_s") if records else None,
            "loss_first": window(records[:4]), "loss_last": window(records[-4:]),
            "collection": json.loads(collect_info.read_text()) if collect_info.exists() else None}
