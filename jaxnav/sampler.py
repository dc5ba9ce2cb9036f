"""Jitted DDPM sampling of G candidates per observation, and the chain's log-likelihood.

Work follows what changes: the encoders run once per observation, the decoder's
cross-attention keys/values of the goal and memory tokens once per observation, the time
token's once per step (shared by the batch), and only the decoder itself per candidate
(``vmap`` over G, ``lax.scan`` over the K steps).

Shapes: B observations, G candidates, K diffusion steps, T = 24 waypoints, A = 3.
"""
from __future__ import annotations

import contextlib
import functools

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxnav import diffusion
from jaxnav.config import PolicyConfig
from jaxnav.model.layers import attention_kernel
from jaxnav.model.navdp import NavDP

TASKS = ("pointgoal", "imagegoal", "pixelgoal", "nogoal")
PRECISIONS = {"float32": (jnp.float32, "highest"), "tf32": (jnp.float32, "tensorfloat32"),
              "tf32-reduce": (jnp.float32, "tensorfloat32"), "bf16": (jnp.bfloat16, "default"),
              "bf16-reduce": (jnp.bfloat16, "default"), "bf16-cudnn": (jnp.bfloat16, "default")}
# precisions whose attention is not the default einsum kernel (`layers.attention_kernel`)
ATTENTION = {"bf16-cudnn": "cudnn", "tf32-reduce": "reduce", "bf16-reduce": "reduce"}
SHORT_TRAJECTORY_M = 0.5  # point/image/pixel goal: shorter candidates keep only their third channel
NOGOAL_SHORT_M = 1.0  # no goal: shorter candidates are penalised before the pick
NOGOAL_PENALTY = 10.0


@struct.dataclass
class Observation:
    images: jnp.ndarray  # [B, M, H, W, 3] RGB in [0, 1], oldest first
    depth: jnp.ndarray  # [B, H, W, 1] metres, 0 where invalid
    goal: jnp.ndarray | None = None  # [B, 3] point (x, y, 1) | [B, H, W, 3] image | [B, H, W, 1] pixel mask


@struct.dataclass
class Chain:
    """Everything the RL update needs of a sampling run."""

    x: jnp.ndarray  # [B, G, K + 1, T, A]: x[:, :, i] is the input of reverse step i (t = K - 1 - i)
    eps: jnp.ndarray  # [B, G, K, T, A] noise predictions
    log_prob: jnp.ndarray  # [B, G, K] log p(x[i+1] | x[i]) at sampling time (std floored as asked)


@struct.dataclass
class Samples:
    actions: jnp.ndarray  # [B, G, T, A] final denoised actions
    trajectories: jnp.ndarray  # [B, G, T, A] cumsum(actions / 4) with NavDP's short-trajectory rule
    critic: jnp.ndarray  # [B, G]
    best: jnp.ndarray  # [B] index of the candidate NavDP follows
    chain: Chain
    memory: jnp.ndarray  # [B, Q, D] conditioning tokens (what a buffer stores instead of images)
    goal_embed: jnp.ndarray  # [B, D]


@struct.dataclass
class Noise:
    init: jnp.ndarray  # [B, G, T, A] x_T
    steps: jnp.ndarray  # [K, B, G, T, A] unit noise of reverse step i (entry for t = 0 unused)


def draw_noise(key: jax.Array, cfg: PolicyConfig, batch: int, num_samples: int) -> Noise:
    init_key, step_key = jax.random.split(key)
    shape = (batch, num_samples, cfg.predict_size, cfg.action_dim)
    return Noise(jax.random.normal(init_key, shape), jax.random.normal(step_key, (cfg.diffusion_steps, *shape)))


def _precision_setting(precision: str) -> tuple:
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
    return PRECISIONS[precision]


@contextlib.contextmanager
def precision_scope(precision: str):
    """The matmul precision and attention kernel of ``precision`` for the computations traced inside.

    ``bf16-cudnn`` is ``bf16`` with cuDNN's fused attention (`layers.attention_kernel`); it needs a GPU.
    ``tf32-reduce`` and ``bf16-reduce`` are ``tf32`` and ``bf16`` with the ``reduce`` attention kernel
    (attentions with T x S under `layers.REDUCE_MAX_PAIRS` by float32 products and reductions, the
    longer ones, such as the ViTs', by matmuls).
    """
    matmul = _precision_setting(precision)[1]
    kernel = ATTENTION.get(precision, "einsum")
    if kernel == "cudnn" and jax.default_backend() != "gpu":
        raise ValueError(f"precision {precision!r} needs a GPU (cuDNN fused attention); "
                         f"this backend is {jax.default_backend()!r}: use 'bf16'")
    with jax.default_matmul_precision(matmul), attention_kernel(kernel):
        yield


def _model(cfg: PolicyConfig, precision: str) -> NavDP:
    return NavDP(cfg, dtype=_precision_setting(precision)[0])


def cast_params(params, precision: str):
    """Parameters in the compute dtype of ``precision`` (do it once, outside the hot loop)."""
    dtype = _precision_setting(precision)[0]
    return jax.tree.map(lambda p: p.astype(dtype), params)


def _apply(model, params, method, *args):
    return model.apply({"params": params}, *args, method=method)


_GOAL_SHAPES = {"pointgoal": lambda s: (3,), "imagegoal": lambda s: (s, s, 3), "pixelgoal": lambda s: (s, s, 1)}


def check_observation(obs: Observation, cfg: PolicyConfig, task: str, noise: Noise | None = None) -> None:
    """ValueError naming the first array whose shape does not fit ``cfg`` and ``task`` (at trace time)."""
    if task not in TASKS:
        raise ValueError(f"task must be one of {TASKS}, got {task!r}")
    b, s, m = obs.images.shape[0], cfg.image_size, cfg.memory_size
    want = {"images": (b, m, s, s, 3), "depth": (b, s, s, 1)}
    if task != "nogoal":
        want["goal"] = (b, *_GOAL_SHAPES[task](s))
    if noise is not None:
        g = noise.init.shape[1] if noise.init.ndim == 4 else 0
        want |= {"noise.init": (b, g, cfg.predict_size, cfg.action_dim),
                 "noise.steps": (cfg.diffusion_steps, b, g, cfg.predict_size, cfg.action_dim)}
    got = {"images": obs.images, "depth": obs.depth, "goal": obs.goal,
           "noise.init": None if noise is None else noise.init, "noise.steps": None if noise is None else noise.steps}
    for name, shape in want.items():
        have = None if got[name] is None else tuple(got[name].shape)
        if have != shape:
            raise ValueError(f"{name} has shape {have}, expected {shape} for task {task!r} with this policy config "
                             f"(batch {b}, image {s}, memory {m})")


def check_finite(**arrays) -> None:
    """ValueError naming the first array [B, ...] that holds NaN or inf, and its bad batch rows.

    Host-side (one device sync), for inputs before they enter a jitted program, which cannot
    raise on values: `sample` given a NaN goal returns NaN trajectories. `jaxnav.agent.Agent`
    checks its camera frames and goals with it (depth is exempt: NavDP zeroes non-finite depth).
    """
    for name, x in arrays.items():
        bad = ~jnp.isfinite(jnp.asarray(x)).reshape(x.shape[0], -1).all(axis=1)
        if bool(bad.any()):
            rows = np.flatnonzero(np.asarray(bad))
            raise ValueError(f"{name} holds NaN or inf at batch rows {rows[:10].tolist()}"
                             + (f" and {len(rows) - 10} more" if len(rows) > 10 else ""))


def encode(params, cfg: PolicyConfig, obs: Observation, task: str, precision: str = "float32"):
    """Memory tokens [B, Q, D] and goal embedding [B, D] (zeros for ``nogoal``)."""
    check_observation(obs, cfg, task)
    model = _model(cfg, precision)
    memory = _apply(model, params, NavDP.encode_memory, obs.images, obs.depth)
    current = obs.images[:, -1]
    if task == "pointgoal":
        goal = _apply(model, params, NavDP.encode_point_goal, obs.goal)
    elif task == "imagegoal":
        goal = _apply(model, params, NavDP.encode_image_goal, obs.goal, current)
    elif task == "pixelgoal":
        goal = _apply(model, params, NavDP.encode_pixel_goal, obs.goal, current)
    elif task == "nogoal":
        goal = jnp.zeros(memory.shape[:1] + memory.shape[-1:], memory.dtype)
    else:
        raise ValueError(f"task must be one of {TASKS}, got {task!r}")
    return memory, goal


def _per_candidate(fn, x, *shared):
    """Apply fn(x_g, *shared) to every candidate x[:, g]; shared inputs are not copied per candidate."""
    return jax.vmap(lambda xg: fn(xg, *shared), in_axes=1, out_axes=1)(x)


def _check_std_floor(std_floor: float) -> None:
    if not std_floor > 0:  # the t = 0 step's std is 1e-10: its log-likelihood would only be rounding
        raise ValueError(f"std_floor must be > 0 (the t = 0 step is deterministic), got {std_floor}")


def denoise(params, cfg: PolicyConfig, memory, goal_embed, noise: Noise, precision: str = "float32",
            std_floor: float = 0.1, unroll: int = 1):
    """Run the reverse chain for every candidate -> (final actions [B, G, T, A], Chain, static kv).

    The chain's log-probabilities come from the noise itself: x[i+1] - mean = std_t z (0 at t = 0),
    scored under a Gaussian whose std is floored at ``std_floor``. ``unroll`` reverse steps
    go into each iteration of the compiled loop (``lax.scan``'s; K = one loop-free program).
    """
    _check_std_floor(std_floor)
    model, sched = _model(cfg, precision), diffusion.make_schedule(cfg.diffusion_steps)
    static = _apply(model, params, NavDP.static_cond_kv, goal_embed, memory)

    def eps_of(xg, tkv):
        return _apply(model, params, NavDP.predict_noise, xg, static, tkv)

    def reverse_step(x, inputs):
        t, z = inputs
        eps = _per_candidate(eps_of, x, _apply(model, params, NavDP.time_kv, t)).astype(x.dtype)
        x_next = diffusion.step(sched, x, eps, t, z)
        logp = diffusion.noise_log_prob(sched, z, t, std_floor)
        return x_next, (x, eps, logp)

    timesteps = jnp.asarray(sched.timesteps)
    final, (xs, eps, logp) = jax.lax.scan(reverse_step, noise.init.astype(jnp.float32), (timesteps, noise.steps),
                                          unroll=unroll)
    chain = Chain(x=jnp.moveaxis(jnp.concatenate([xs, final[None]], axis=0), 0, 2), eps=jnp.moveaxis(eps, 0, 2),
                  log_prob=jnp.moveaxis(logp, 0, -1))
    return final, chain, static


def score(params, cfg: PolicyConfig, actions, static, precision: str = "float32"):
    """Critic values [B, G] of actions [B, G, T, A]."""
    model = _model(cfg, precision)
    crit = _per_candidate(lambda xg: _apply(model, params, NavDP.critic, xg, static), actions)
    return crit.astype(jnp.float32)


def critic_features(params, cfg: PolicyConfig, actions, static, precision: str = "float32"):
    """The pooled features [B, G, D] that ``critic_head`` maps to the critic values of actions [B, G, T, A]."""
    model = _model(cfg, precision)
    feats = _per_candidate(lambda xg: _apply(model, params, NavDP.critic_features, xg, static), actions)
    return feats.astype(jnp.float32)


def to_trajectories(actions, task: str):
    """NavDP's cumsum(actions / 4), zeroing x, y of short candidates for goal-directed tasks."""
    traj = jnp.cumsum(actions / 4.0, axis=-2)
    if task == "nogoal":
        return traj
    short = jnp.linalg.norm(traj[..., -1, :2], axis=-1) < SHORT_TRAJECTORY_M
    return jnp.where(short[..., None, None], traj * jnp.asarray([0.0, 0.0, 1.0]), traj)


def _pick_values(critic, actions, task: str):
    if task != "nogoal":
        return critic
    length = jnp.linalg.norm(jnp.cumsum(actions / 4.0, axis=-2)[..., -1, :2], axis=-1)
    return jnp.where(length < NOGOAL_SHORT_M, critic - NOGOAL_PENALTY, critic)


@functools.partial(jax.jit, static_argnames=("cfg", "task", "precision", "std_floor", "unroll"))
def sample(params, cfg: PolicyConfig, obs: Observation, noise: Noise, task: str = "pointgoal",
           precision: str = "float32", std_floor: float = 0.1, unroll: int = 1) -> Samples:
    """Sample G = noise.init.shape[1] candidates for each of B observations (one compiled program)."""
    check_observation(obs, cfg, task, noise)
    with precision_scope(precision):
        memory, goal = encode(params, cfg, obs, task, precision)
        actions, chain, static = denoise(params, cfg, memory, goal, noise, precision, std_floor, unroll)
        critic = _pick_values(score(params, cfg, actions, static, precision), actions, task)
    return Samples(actions=actions, trajectories=to_trajectories(actions, task), critic=critic,
                   best=jnp.argmax(critic, axis=-1), chain=chain, memory=memory.astype(jnp.float32),
                   goal_embed=goal.astype(jnp.float32))


def chain_log_prob(params, cfg: PolicyConfig, memory, goal_embed, chain_x, k_prime: int = 7,
                   std_floor: float = 0.1, precision: str = "float32"):
    """log p_theta(x[i+1] | x[i], o) for the last ``k_prime`` reverse steps -> [B, G, k_prime].

    chain_x [B, G, K + 1, T, A]; step j of the result is reverse step K - k_prime + j, at
    t = k_prime - 1 - j (so the deterministic t = 0 step comes last). The std is floored at
    ``std_floor`` (the t = 0 step has std 0 in DDPM).
    """
    k = cfg.diffusion_steps
    if not 1 <= k_prime <= k:
        raise ValueError(f"k_prime must be in [1, {k}], got {k_prime}")
    _check_std_floor(std_floor)
    model, sched = _model(cfg, precision), diffusion.make_schedule(k)
    with precision_scope(precision):
        static = _apply(model, params, NavDP.static_cond_kv, goal_embed, memory)
        steps = jnp.arange(k - k_prime, k)

        def one_step(i):
            t = k - 1 - i
            x_t = chain_x[:, :, i]
            tkv = _apply(model, params, NavDP.time_kv, t)
            eps = _per_candidate(lambda xg: _apply(model, params, NavDP.predict_noise, xg, static, tkv), x_t)
            return diffusion.step_log_prob(sched, x_t, chain_x[:, :, i + 1], eps.astype(jnp.float32), t, std_floor)

        return jnp.moveaxis(jax.vmap(one_step)(steps), 0, -1)


def replay_pointgoal(cfg: PolicyConfig, params, goal, images, depths, init_noise, step_noise) -> dict:
    """NavDP's ``predict_pointgoal_action`` with explicit noise (float32): trajectories and critic."""
    obs = Observation(images=jnp.asarray(images), depth=jnp.asarray(depths), goal=jnp.asarray(goal))
    out = sample(params, cfg, obs, Noise(jnp.asarray(init_noise), jnp.asarray(step_noise)))
    return {"trajectories": jax.device_get(out.trajectories), "critic": jax.device_get(out.critic)}
