"""Evaluation on fixed start/goal episodes: SR, SPL, collisions, and trajectory-bundle pictures.

The named splits read their episodes from NavDP-format files shipped in ``jaxnav/episodes``
(written once by ``write_split_episodes``), so they stay the same whatever becomes of the
episode generator: at least 500 per split (8 x 63 seen, 4 x 125 unseen).

Every (scene, episode) runs once per seed in a batch of envs without auto-reset; the seed
changes the policy's sampling noise. The executed candidate follows NavDP's rule (highest
critic, with the stop rule of NavDP's evaluation). With ``EvalConfig.chunk_envs`` a seed's envs
run in parts, each saved as it ends, so that an evaluation spans calls (`evaluate`); env i's
reset and noise are the same in whichever part it runs.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from jaxnav import agent, reward, sampler
from jaxnav.collect import policy_observation, summarize
from jaxnav.config import PolicyConfig
from jaxnav.envs import env_scenes, load_scene
from jaxnav.fileio import atomic_write_json, atomic_write_text
from jaxnav.runlog import policy_digest
from mjx_envs import task, wrappers
from mjx_envs.scene import episodes as ep

SEEN = tuple(f"cluttered-hard:{i}" for i in range(8))  # the training pool of `train.paper()`
UNSEEN = tuple(f"cluttered-hard:{i}" for i in range(100, 104))
HOME_SEEN = tuple(f"home:{i}" for i in range(8))  # the training pool of `train.paper_home()`
HOME_UNSEEN = tuple(f"home:{i}" for i in range(100, 104))
SPLIT_SCENES = {"seen": SEEN, "unseen": UNSEEN, "home-seen": HOME_SEEN, "home-unseen": HOME_UNSEEN}
SPLIT_EPISODES = {"seen": 63, "unseen": 125, "home-seen": 63, "home-unseen": 125}  # per scene
EPISODES_DIR = Path(__file__).with_name("episodes")


def episodes_file(spec: str) -> Path:
    """The shipped start/goal file of a split scene, e.g. ``cluttered-hard_3_pointgoal_start_goal_pairs.npy``."""
    return EPISODES_DIR / (spec.replace(":", "_") + ep.SUFFIX)


def write_split_episodes(out_dir=EPISODES_DIR) -> list[Path]:
    """Generates every split scene's episodes (the generator's first ``SPLIT_EPISODES``) as NavDP files."""
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    return [ep.write_pairs(Path(out_dir) / episodes_file(s).name, load_scene(s, SPLIT_EPISODES[name])[1])
            for name, scenes in SPLIT_SCENES.items() for s in scenes]


SPLITS = {name: tuple(f"{s}?episodes={episodes_file(s)}" for s in scenes) for name, scenes in SPLIT_SCENES.items()}


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    episodes_per_scene: int = 8
    max_episode_time: float = 120.0
    stop_threshold: float | None = -3.0  # NavDP's evaluation; None disables the stop rule
    pictures: int = 2  # episodes drawn as trajectory bundles
    precision: str = "float32"
    min_batch: int = 32  # smallest batch the running episodes are packed into as others end (see run_episodes)
    chunk_envs: int | None = None  # envs per resumable part of a seed's evaluation (None: all at once)


def make_policy_step(policy_cfg: PolicyConfig, cfg: EvalConfig, env):
    """Jitted ``step(params, states, noise) -> (states, samples)``: sample with ``noise`` (the
    envs' rows of `draw_part_noise`), pick by NavDP's rule, act. Nothing in it depends on the
    scenes or on how many envs the evaluation has, so every evaluation of one scene family and
    batch size shares one compiled program (and the persistent compilation cache hits)."""

    @jax.jit
    def step(params, states, noise):
        s = sampler.sample(params, policy_cfg, policy_observation(states.obs, policy_cfg), noise,
                           precision=cfg.precision)
        if cfg.stop_threshold is None:
            chosen = jnp.take_along_axis(s.trajectories, s.best[:, None, None, None], axis=1)[:, 0]
        else:
            chosen = agent.stop_rule_per_env(s.trajectories, s.critic, s.best, cfg.stop_threshold)
        return env.step(states, chosen), s

    return step


@functools.partial(jax.jit, static_argnums=(1, 2))
def draw_part_noise(key, policy_cfg: PolicyConfig, n: int, idx) -> sampler.Noise:
    """The sampling noise of envs ``idx`` of all ``n`` at one tick: env i's is row i of one draw
    for all n, whichever batch it runs in."""
    full = sampler.draw_noise(key, policy_cfg, n, policy_cfg.num_samples)
    return sampler.Noise(full.init[idx], full.steps[:, idx])


@jax.jit
def _candidate_rewards(actions, obs):
    """GRPO rewards [B, G] of the candidates, for the pictures (not needed to act)."""
    return reward.batch_group_reward(jnp.cumsum(actions / 4.0, axis=-2)[..., :2], obs.target, obs.depth,
                                     reward.RewardConfig())


def _setup(policy_cfg: PolicyConfig, specs: tuple[str, ...], cfg: EvalConfig):
    """Envs (one per episode), their scenes and episodes, and the jitted reset and policy step
    (shared by configs that differ only in what the step does not use)."""
    return _cached_setup(policy_cfg, specs, dataclasses.replace(cfg, pictures=0, min_batch=0, chunk_envs=None))


@functools.lru_cache(maxsize=8)
def _cached_setup(policy_cfg: PolicyConfig, specs: tuple[str, ...], cfg: EvalConfig):
    n = len(specs) * cfg.episodes_per_scene
    scene_batch, pools, template = env_scenes(specs, len(specs), cfg.episodes_per_scene)
    scenes = jax.tree.map(lambda x: np.repeat(x, cfg.episodes_per_scene, axis=0), scene_batch)
    episodes = jax.tree.map(lambda x: x.reshape(n, *x.shape[2:]), pools)
    pg = task.PointGoal(template, task.PointGoalConfig(max_time=cfg.max_episode_time))
    env = wrappers.VmapWrapper(pg)
    return pg, scenes, episodes, jax.jit(env.reset), make_policy_step(policy_cfg, cfg, env)


def batch_sizes(n: int, min_batch: int) -> list[int]:
    """The batches an evaluation of n envs runs in: n, then the powers of two below n down to min_batch."""
    sizes, b = [n], 1 << max(n - 1, 1).bit_length() - 1
    while min_batch <= b < n:
        sizes.append(b)
        b //= 2
    return sizes


@jax.jit
def _gather(full, idx):
    return jax.tree.map(lambda x: x[idx], full)


@jax.jit
def _scatter(full, idx, part):
    return jax.tree.map(lambda x, y: x.at[idx].set(y), full, part)


class _Packer:
    """Runs the step on the envs still going, packed into the smallest of ``batch_sizes`` that holds
    them; each smaller batch's program is compiled in the background from the start. Done envs fill
    the spare slots (a done env's step leaves it unchanged). ``noise(key, env_ids)`` gives the
    envs' sampling noise; env ids are ``offset`` + index in ``states``."""

    def __init__(self, step, noise, params, states, key, sizes, offset: int = 0):
        self.step, self.noise, self.full, self.idx, self.offset = step, noise, states, np.arange(sizes[0]), offset
        self.live, self.sizes = states, sizes
        self.pool = ThreadPoolExecutor(max_workers=2)
        self.programs = {b: self.pool.submit(self._compile, params, states, key, b) for b in sizes[1:]}

    def _compile(self, params, states, key, b):
        noise = self.noise(key, self.offset + np.arange(b))  # compiles the draw for this batch too
        return self.step.lower(params, _gather(states, np.arange(b)), noise).compile()

    def __call__(self, params, key):
        b = len(self.idx)
        run = self.step if b == self.sizes[0] else self.programs[b].result()
        self.live, samples = run(params, self.live, self.noise(key, self.offset + self.idx))
        return samples

    def repack(self, done: np.ndarray) -> None:
        """After a tick: the live envs into a smaller batch if they now fit one."""
        running = int((~done).sum())
        fits = [b for b in self.sizes if running <= b < len(self.idx)]
        if not fits:
            return
        self.full = _scatter(self.full, self.idx, self.live)
        all_done = np.asarray(self.full.done)
        keep = np.flatnonzero(~all_done)
        self.idx = np.sort(np.concatenate([keep, np.flatnonzero(all_done)[:min(fits) - len(keep)]]))
        self.live = _gather(self.full, self.idx)

    def result(self):
        self.pool.shutdown(wait=False, cancel_futures=True)
        return _scatter(self.full, self.idx, self.live)


def run_episodes(params, policy_cfg: PolicyConfig, specs, cfg: EvalConfig, seed: int, out_dir=None,
                 envs: range | None = None):
    """One episode per (scene, episode index), or only those of the env indices ``envs`` (a
    contiguous range of them); returns the per-episode records. As episodes end, the rest run
    packed into smaller batches (``batch_sizes``; same noise per env, so the same episodes up to
    floating-point effects of the batch size)."""
    n = len(specs) * cfg.episodes_per_scene
    envs = range(n) if envs is None else envs
    if envs.step != 1 or not 0 <= envs.start < envs.stop <= n:
        raise ValueError(f"envs {envs} is not a contiguous, non-empty range of the {n} envs")
    pg, scenes, episodes, reset, step = _setup(policy_cfg, tuple(specs), cfg)
    k_reset, k_ticks = jax.random.split(jax.random.key(seed))
    device = jax.devices()[0]  # params and states committed alike: the step then compiles once
    params = jax.device_put(params, device)
    part = lambda tree: jax.tree.map(lambda x: x[envs.start:envs.stop], tree)
    states = jax.device_put(reset(jax.random.split(k_reset, n)[envs.start:envs.stop], part(scenes), part(episodes)),
                            device)
    max_ticks = int(round(cfg.max_episode_time / pg.cfg.tick))
    noise = lambda key, ids: draw_part_noise(key, policy_cfg, n, ids)
    packer = _Packer(step, noise, params, states, jax.random.fold_in(k_ticks, 0), batch_sizes(len(envs), cfg.min_batch),
                     envs.start)
    shots = []
    for t in tqdm(range(max_ticks), desc=f"eval seed {seed}", leave=False):
        obs = packer.live.obs
        s = packer(params, jax.random.fold_in(k_ticks, t))
        if t in (0, max_ticks // 4) and out_dir is not None:
            shots.append((t, jax.device_get((obs, s.trajectories, _candidate_rewards(s.actions, obs)))))
        done = np.asarray(packer.live.done)
        if done.all():
            break
        packer.repack(done)
    states = packer.result()
    m = jax.device_get(task.metrics(states, pg.cfg.tick))
    records = [{"scene": specs[e // cfg.episodes_per_scene], "episode": e % cfg.episodes_per_scene, "seed": seed,
                **{k: float(v[i]) for k, v in m.items()}, "done": bool(states.done[i])} for i, e in enumerate(envs)]
    if out_dir is not None:
        draw_bundles(out_dir, seed, shots[:cfg.pictures])
    return records


def draw_bundles(out_dir, seed, shots):
    """Candidates over the camera image and top-down around the robot, coloured by reward."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cam = reward.RewardConfig()
    for t, (obs, traj, rewards) in shots:
        fig, (a_img, a_top) = plt.subplots(1, 2, figsize=(10, 4.5))
        i = 0
        a_img.imshow(np.asarray(obs.frames[i, -1]))
        norm = plt.Normalize(float(rewards[i].min()), float(rewards[i].max()) + 1e-6)
        cmap = plt.get_cmap("viridis")
        for g in range(traj.shape[1]):
            xy = np.asarray(traj[i, g, :, :2])
            depth = xy[:, 0] - cam.camera_x
            ahead = depth > 0.05
            u = cam.cx - cam.fx * xy[ahead, 1] / depth[ahead]  # ground points: robot y is camera -x
            v = cam.cy + cam.fy * cam.camera_height / depth[ahead]
            a_img.plot(u, v, color=cmap(norm(float(rewards[i, g]))), lw=1.2)
            a_top.plot(-xy[:, 1], xy[:, 0], color=cmap(norm(float(rewards[i, g]))), lw=1.2)
        a_img.set_xlim(0, obs.frames.shape[-2])
        a_img.set_ylim(obs.frames.shape[-3], 0)
        a_img.set_title(f"camera, tick {t}")
        a_top.plot(-float(obs.target[i, 1]), float(obs.target[i, 0]), "r*", ms=12)  # the goal the rewards score
        a_top.set_aspect("equal")
        a_top.set_title("candidates (robot frame, x forward)")
        fig.colorbar(plt.cm.ScalarMappable(norm=norm, cmap=cmap), ax=a_top, label="reward")
        fig.tight_layout()
        fig.savefig(out_dir / f"bundle_seed{seed}_tick{t}.png", dpi=90)
        plt.close(fig)


def aggregate(records: list[dict]) -> dict:
    """Per-seed and mean metrics (SR, SPL, collisions per episode, collision fraction)."""
    per_seed = {}
    for seed in sorted({r["seed"] for r in records}):
        rs = [r for r in records if r["seed"] == seed]
        per_seed[seed] = summarize(rs)
    keys = ("success_rate", "spl", "collisions_per_episode", "collision_episode_fraction")
    mean = {k: float(np.mean([v[k] for v in per_seed.values()])) for k in keys}
    return {"per_seed": per_seed, "mean": mean, "episodes": len(records)}


def settings(specs, seeds, cfg: EvalConfig) -> dict:
    """What an evaluation's figures depend on besides the policy (kept in its summary)."""
    return {"scenes": list(specs), "seeds": [int(s) for s in seeds], "episodes_per_scene": cfg.episodes_per_scene,
            "max_episode_time": cfg.max_episode_time, "stop_threshold": cfg.stop_threshold, "precision": cfg.precision}


def markdown(summary: dict, title: str) -> str:
    lines = [f"### {title}", "", "| seed | episodes | SR | SPL | collisions / episode | episodes with a collision |",
             "|---|---|---|---|---|---|"]
    for seed, m in summary["per_seed"].items():
        lines.append(f"| {seed} | {m['episodes']} | {m['success_rate']:.3f} | {m['spl']:.3f} | "
                     f"{m['collisions_per_episode']:.2f} | {m['collision_episode_fraction']:.3f} |")
    m = summary["mean"]
    lines.append(f"| mean | {summary['episodes']} | {m['success_rate']:.3f} | {m['spl']:.3f} | "
                 f"{m['collisions_per_episode']:.2f} | {m['collision_episode_fraction']:.3f} |")
    return "\n".join(lines) + "\n"


def chunks(n: int, size: int | None) -> list[range]:
    """The env ranges a seed's ``n`` envs run in: parts of ``size`` (the last one shorter), or one."""
    size = size or n
    return [range(a, min(a + size, n)) for a in range(0, n, size)]


def part_path(out_dir, seed: int, envs: range) -> Path:
    return Path(out_dir) / "parts" / f"seed{seed}-envs{envs.start}-{envs.stop}.json"


def part_seconds(out_dir, device: str | None = None) -> list[float]:
    """Seconds each saved part of the evaluation in ``out_dir`` took (only those run on ``device``,
    a device kind, if given)."""
    parts = [json.loads(f.read_text()) for f in sorted(Path(out_dir).glob("parts/*.json"))]
    return [p["seconds"] for p in parts if device is None or p.get("device") == device]


def _saved_part(path: Path, made_by: dict) -> dict | None:
    """A saved part (``records``, ``seconds``), if it was made with the same settings and policy."""
    if not path.exists():
        return None
    part = json.loads(path.read_text())
    return part if part["made_by"] == made_by else None


def _run_part(params, policy_cfg: PolicyConfig, specs, cfg: EvalConfig, seed: int, pictures, envs: range):
    """`run_episodes` over ``envs``; a part shorter than ``cfg.chunk_envs`` runs as the last
    ``chunk_envs`` envs, its own records kept, so that all parts share one batch size and program."""
    run = range(max(0, envs.stop - cfg.chunk_envs), envs.stop) if cfg.chunk_envs else envs
    return run_episodes(params, policy_cfg, specs, cfg, seed, pictures, run)[envs.start - run.start:]


def evaluate(params, policy_cfg: PolicyConfig, specs, seeds, cfg: EvalConfig, out_dir,
             deadline: float | None = None) -> dict | None:
    """Runs every seed, writes ``episodes.json``, ``summary.json`` and ``summary.md`` to ``out_dir``.

    The summary also records what made it: the settings (`settings`), the policy's digest, the
    devices its parts ran on and the seconds they took. With ``cfg.chunk_envs`` each part is saved under
    ``out_dir/parts`` as it ends and a later call reuses the parts made with the same settings
    and policy; given ``deadline`` (``time.monotonic()``) no part starts that the latest one of
    this call says would overrun it (all parts share one program: only a call's first part can
    include its compilation), and the call then returns None (the evaluation unfinished)."""
    out_dir = Path(out_dir)
    for spec in specs:
        have = len(load_scene(spec, cfg.episodes_per_scene)[1])
        if have < cfg.episodes_per_scene:
            raise ValueError(f"scene {spec!r} has {have} episodes, fewer than the {cfg.episodes_per_scene} asked for")
    out_dir.mkdir(parents=True, exist_ok=True)
    made_by = {**settings(specs, seeds, cfg), "policy_digest": policy_digest(params)}
    records, seconds, latest, devices = [], 0.0, 0.0, set()
    device = jax.devices()[0].device_kind
    for seed in seeds:
        for envs in chunks(len(specs) * cfg.episodes_per_scene, cfg.chunk_envs):
            path = part_path(out_dir, seed, envs)
            saved = _saved_part(path, made_by) if cfg.chunk_envs else None
            if saved is not None:
                records, seconds = records + saved["records"], seconds + saved["seconds"]
                devices.add(saved.get("device", "device not recorded"))  # parts made before parts named theirs
                continue
            if deadline is not None and time.monotonic() + 1.1 * latest > deadline:
                return None
            t0 = time.monotonic()
            pictures = out_dir if cfg.pictures and envs.start == 0 else None
            part = _run_part(params, policy_cfg, specs, cfg, seed, pictures, envs)
            took = round(time.monotonic() - t0, 1)
            if cfg.chunk_envs:
                path.parent.mkdir(exist_ok=True)
                atomic_write_json(path, {"made_by": made_by, "device": device, "seconds": took, "records": part})
            records, seconds, latest = records + part, seconds + took, took
            devices.add(device)
    summary = {**aggregate(records), **made_by, "device": " + ".join(sorted(devices)), "seconds": round(seconds, 1)}
    atomic_write_json(out_dir / "episodes.json", records)
    atomic_write_text(out_dir / "summary.md", markdown(summary, f"{len(specs)} scenes x {cfg.episodes_per_scene} episodes"))
    atomic_write_json(out_dir / "summary.json", summary)  # last: its presence marks the evaluation done
    return summary
