"""NavDP's agent in JAX: raw camera frames -> policy inputs, the frame queue, and the stop rule.

Everything is jittable and works on leading batch axes. Resizing reproduces OpenCV's
``cv2.resize`` (INTER_LINEAR: half-pixel centres, clamped borders, no antialiasing; and
INTER_NEAREST): source taps and weights depend only on static shapes, so they are computed once
in NumPy at trace time, the way OpenCV computes them, and applied as gathers. uint8 images take
OpenCV's fixed-point path (bit-exact), float images its float path (within float32 rounding).

NavDP's resize-and-pad, for a long side ``S`` (224): scale by ``prop = S / max(H, W)`` (output
size ``round(H * prop)``, source coordinates mapped with ``1 / prop``), zero-pad
``(S - h) // 2`` on *both* sides of each axis, and, where that leaves one row or column short
(odd remainder), bilinearly stretch the padded image to ``S x S``.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jaxnav.config import PolicyConfig
from jaxnav.sampler import Observation, Samples, check_finite, draw_noise, sample


@dataclass(frozen=True)
class AgentConfig:
    """NavDP's agent settings (its evaluation's values)."""

    image_size: int = 224
    memory_size: int = 8
    max_depth: float = 5.0  # metres; deeper pixels are zeroed after resizing
    min_depth: float = 0.1
    goal_x: tuple[float, float] = (0.0, 10.0)  # metres, forward
    goal_y: tuple[float, float] = (-10.0, 10.0)  # metres, left
    stop_threshold: float = -3.0
    stop_top_k: int = 2  # candidates per env whose mean y gives the stop rule's side
    goal_box: int = 20  # pixel-goal box side, camera pixels
    edge_band: int = 10  # pixel-goal band width at the image edge, camera pixels

    @classmethod
    def for_policy(cls, cfg: PolicyConfig, **kw) -> "AgentConfig":
        """An agent whose image and memory sizes follow ``cfg``."""
        return cls(image_size=cfg.image_size, memory_size=cfg.memory_size, **kw)


@struct.dataclass
class AgentState:
    frames: jnp.ndarray  # [B, M, S, S, 3] processed RGB, oldest first, zero frames in front


# -- OpenCV resizing --------------------------------------------------------------------

_COEF_BITS = 11  # OpenCV's INTER_RESIZE_COEF_BITS: fixed-point weights of the uint8 path


def _linear_taps(src: int, dst: int, inv_scale: float, coord_dtype, clamp_weight: bool):
    """cv2 INTER_LINEAR along one axis -> (first tap, second tap, weight of the second).

    OpenCV clamps the weight to 0 at the borders of the columns only; rows keep it, with both taps
    clipped onto the same edge row.
    """
    pos = ((np.arange(dst) + 0.5) * (1.0 / inv_scale) - 0.5).astype(coord_dtype)
    i0 = np.floor(pos).astype(np.int32)
    w1 = pos - i0
    if clamp_weight:
        w1[(i0 < 0) | (i0 >= src - 1)] = 0.0
    return np.clip(i0, 0, src - 1), np.clip(i0 + 1, 0, src - 1), w1


def _weights(w1, axis: int, fixed: bool):
    """(w0, w1) shaped to broadcast along ``axis``: float32, or OpenCV's rounded 11-bit integers."""
    w0 = 1.0 - w1
    if fixed:
        w0, w1 = (np.rint(w * (1 << _COEF_BITS)).astype(np.int32) for w in (w0, w1))
    else:
        w0, w1 = w0.astype(np.float32), w1.astype(np.float32)
    shape = (-1,) + (1,) * (-axis - 1)
    return jnp.asarray(w0.reshape(shape)), jnp.asarray(w1.reshape(shape))


def _lerp_taps(x, axis: int, dst: int, inv_scale: float, fixed: bool):
    i0, i1, w1 = _linear_taps(x.shape[axis], dst, inv_scale, np.float32 if fixed else np.float64, axis == -2)
    w0, w1 = _weights(w1, axis, fixed)
    return jnp.take(x, i0, axis=axis), jnp.take(x, i1, axis=axis), w0, w1


def _linear(img, out_hw: tuple[int, int], inv_scale: tuple[float, float]):
    """cv2.resize INTER_LINEAR of the (H, W) axes of [..., H, W, C]: columns first, then rows.

    float: OpenCV's float path (source coordinates in float64, float32 sums). uint8: its
    fixed-point path (float32 coordinates, 11-bit weights, rows blended as its SIMD kernel does).
    """
    fixed = img.dtype == jnp.uint8
    x = img.astype(jnp.int32 if fixed else jnp.float32)
    a, b, w0, w1 = _lerp_taps(x, -2, out_hw[1], inv_scale[1], fixed)
    x = a * w0 + b * w1
    a, b, w0, w1 = _lerp_taps(x, -3, out_hw[0], inv_scale[0], fixed)
    if not fixed:
        return a * w0 + b * w1
    rows = ((a >> 4) * w0 >> 16) + ((b >> 4) * w1 >> 16)
    return jnp.clip((rows + 2) >> 2, 0, 255).astype(jnp.uint8)


def _nearest(img, out_hw: tuple[int, int], inv_scale: tuple[float, float]):
    """cv2.resize INTER_NEAREST: source index floor(i / scale), no half-pixel offset."""
    for axis, dst, inv in ((-2, out_hw[1], inv_scale[1]), (-3, out_hw[0], inv_scale[0])):
        src = np.minimum(np.floor(np.arange(dst) * (1.0 / inv)).astype(np.int32), img.shape[axis] - 1)
        img = jnp.take(img, src, axis=axis)
    return img


def _resize(img, out_hw: tuple[int, int], inv_scale: tuple[float, float], nearest: bool = False):
    if img.shape[-3:-1] == out_hw:
        return img
    return (_nearest if nearest else _linear)(img, out_hw, inv_scale)


def resize_pad(img, size: int, interpolation: str = "linear"):
    """NavDP's resize so the longer side is ``size``, then centred zero padding -> [..., size, size, C].

    ``interpolation`` ("linear" or "nearest") is that of the first resize; the stretch that
    fixes odd remainders is always bilinear, as in NavDP. uint8 stays uint8; anything else
    becomes float32.
    """
    if interpolation not in ("linear", "nearest"):
        raise ValueError(f"interpolation must be 'linear' or 'nearest', got {interpolation!r}")
    if img.dtype != jnp.uint8:
        img = img.astype(jnp.float32)
    h, w = img.shape[-3:-1]
    prop = size / max(h, w)
    out = (int(np.rint(h * prop)), int(np.rint(w * prop)))
    img = _resize(img, out, (prop, prop), nearest=interpolation == "nearest")
    ph, pw = (max((size - n) // 2, 0) for n in out)
    img = jnp.pad(img, [(0, 0)] * (img.ndim - 3) + [(ph, ph), (pw, pw), (0, 0)])
    padded = img.shape[-3:-1]
    return _resize(img, (size, size), (size / padded[0], size / padded[1]))


# -- observations -----------------------------------------------------------------------


def process_rgb(rgb, cfg: AgentConfig = AgentConfig()):
    """Camera RGB [..., H, W, 3] (uint8, or float on the same 0-255 scale) -> [..., S, S, 3] in [0, 1]."""
    return resize_pad(jnp.asarray(rgb), cfg.image_size).astype(jnp.float32) / 255.0


def process_depth(depth, cfg: AgentConfig = AgentConfig()):
    """Depth [..., H, W] or [..., H, W, 1] in metres -> [..., S, S, 1].

    Non-finite values become 0 (NavDP: inf), then resize and pad, and only then values outside
    [min_depth, max_depth] become 0, so invalid pixels blend into their neighbours first.
    """
    depth = jnp.asarray(depth, jnp.float32)
    if depth.ndim < 3 or depth.shape[-1] != 1:
        depth = depth[..., None]
    depth = resize_pad(jnp.where(jnp.isfinite(depth), depth, 0.0), cfg.image_size)
    return jnp.where((depth > cfg.max_depth) | (depth < cfg.min_depth), 0.0, depth)


def clip_goal(goal, cfg: AgentConfig = AgentConfig()):
    """Point goal [..., 2] (x, y) or [..., 3] (x, y, 1) in the robot frame -> clipped [..., 3].

    NavDP clips the whole vector to [-10, 10] and then x to [0, 10]: the third channel shares
    y's bounds.
    """
    goal = jnp.asarray(goal, jnp.float32)
    if goal.shape[-1] == 2:
        goal = jnp.concatenate([goal, jnp.ones_like(goal[..., :1])], axis=-1)
    lo = jnp.asarray([cfg.goal_x[0], cfg.goal_y[0], cfg.goal_y[0]])
    hi = jnp.asarray([cfg.goal_x[1], cfg.goal_y[1], cfg.goal_y[1]])
    return jnp.clip(goal, lo, hi)


def pixel_goal_mask(u, v, width: int, height: int, cfg: AgentConfig = AgentConfig()):
    """Pixel-goal mask for goal pixel (u = column, v = row) of a width x height camera -> [..., S, S, 1].

    NavDP's rule, first match wins: a ``edge_band``-pixel band along the left edge if
    ``u - goal_box/2 <= 0``, else the top edge if ``v - goal_box/2 <= 0``, else the right edge if
    ``u + goal_box/2 >= width``, else the bottom edge if ``v + goal_box/2 >= height``; otherwise the
    box rows [v - goal_box/2, v + goal_box/2), columns [u - goal_box/2, u + goal_box/2).
    Coordinates are integers (floats are truncated). The 0/255 mask is resized (nearest), padded
    and scaled to [0, 1]; NavDP's three identical channels averaged are this one channel.
    """
    u = jnp.asarray(u).astype(jnp.int32)[..., None, None]
    v = jnp.asarray(v).astype(jnp.int32)[..., None, None]
    rows, cols = jnp.arange(height)[:, None], jnp.arange(width)[None, :]
    half, band = cfg.goal_box // 2, cfg.edge_band
    left, top = u - half <= 0, v - half <= 0
    right, bottom = u + half >= width, v + half >= height
    box = (rows >= v - half) & (rows < v + half) & (cols >= u - half) & (cols < u + half)
    mask = jnp.where(left, cols < band, jnp.where(top, rows < band, jnp.where(
        right, cols >= width - band, jnp.where(bottom, rows >= height - band, box))))
    mask = jnp.where(mask, 255, 0).astype(jnp.uint8)[..., None]
    return resize_pad(mask, cfg.image_size, "nearest").astype(jnp.float32) / 255.0


# -- memory queue -----------------------------------------------------------------------


def init_state(batch: int, cfg: AgentConfig = AgentConfig()) -> AgentState:
    """Empty queues: zero frames."""
    return AgentState(jnp.zeros((batch, cfg.memory_size, cfg.image_size, cfg.image_size, 3), jnp.float32))


def push(state: AgentState, frames, reset_mask=None) -> AgentState:
    """Drop each queue's oldest frame and append frames [B, S, S, 3]; queues where reset_mask [B] is
    True are emptied (zeroed) first, so they restart with this frame."""
    old = state.frames
    if reset_mask is not None:
        old = jnp.where(jnp.asarray(reset_mask)[:, None, None, None, None], 0.0, old)
    return AgentState(jnp.concatenate([old[:, 1:], frames[:, None].astype(old.dtype)], axis=1))


# -- trajectory choice ------------------------------------------------------------------


def stop_rule(trajectories, critic, best, threshold: float, top_k: int = 2):
    """The trajectory each env follows [B, T, 3], with NavDP's stop rule.

    trajectories [B, G, T, 3], critic [B, G], best [B]. If the highest critic value over the whole
    batch is below ``threshold``, every chosen trajectory gets x = 0 and y = sign of the mean y
    over the ``top_k`` best candidates of every env and all their waypoints (NavDP's
    ``positive_trajectory``, its two best; ``top_k=1`` uses only the followed ones); the third
    channel is kept. The tracker then turns toward a point 1 m to that side.
    """
    chosen = jnp.take_along_axis(trajectories, best[:, None, None, None], axis=1)[:, 0]
    top = jax.lax.top_k(critic, min(top_k, critic.shape[-1]))[1]  # NavDP's [:, 0:2] slice with fewer samples
    side = jnp.sign(jnp.mean(jnp.take_along_axis(trajectories[..., 1], top[:, :, None], axis=1)))
    stopped = chosen.at[..., 0].set(0.0).at[..., 1].set(side)
    return jnp.where(jnp.max(critic) < threshold, stopped, chosen)


def stop_rule_per_env(trajectories, critic, best, threshold: float, top_k: int = 2):
    """`stop_rule` for each env on its own (as NavDP's agent with one env per call), so that
    batched envs, e.g. the episodes of one evaluation, do not decide each other's stops."""
    one = lambda t, c, b: stop_rule(t[None], c[None], b[None], threshold, top_k)[0]
    return jax.vmap(one)(trajectories, critic, best)


# -- the whole agent --------------------------------------------------------------------


@dataclass(frozen=True)
class Agent:
    """NavDP's point-goal agent: preprocessing, queue, jitted sampler and stop rule in one program."""

    config: AgentConfig = AgentConfig()
    num_samples: int | None = None  # candidates per env; None: the policy config's
    precision: str = "float32"

    def init_state(self, batch: int) -> AgentState:
        return init_state(batch, self.config)

    def step(self, params, cfg: PolicyConfig, state: AgentState, rgb, depth, goal, key,
             reset_mask=None) -> tuple[AgentState, jnp.ndarray, Samples]:
        """rgb [B, H, W, 3], depth [B, H, W(, 1)] metres, goal [B, 2 | 3] -> (state, chosen [B, T, 3], samples).

        ``reset_mask`` [B] empties those envs' queues first (NavDP's ``reset_env``). A NaN or inf
        in ``rgb`` or ``goal`` is a ValueError naming the envs (non-finite depth is NavDP's 0).
        """
        if (self.config.image_size, self.config.memory_size) != (cfg.image_size, cfg.memory_size):
            raise ValueError(f"AgentConfig (image_size, memory_size) = {(self.config.image_size, self.config.memory_size)} "
                             f"must match the PolicyConfig's {(cfg.image_size, cfg.memory_size)} (use AgentConfig.for_policy)")
        check_finite(rgb=rgb, goal=goal)
        return _step(self, params, cfg, state, rgb, depth, goal, key, reset_mask)


@functools.partial(jax.jit, static_argnames=("agent", "cfg"))
def _step(agent: Agent, params, cfg: PolicyConfig, state, rgb, depth, goal, key, reset_mask):
    ac = agent.config
    state = push(state, process_rgb(rgb, ac), reset_mask)
    obs = Observation(images=state.frames, depth=process_depth(depth, ac), goal=clip_goal(goal, ac))
    noise = draw_noise(key, cfg, rgb.shape[0], agent.num_samples or cfg.num_samples)
    samples = sample(params, cfg, obs, noise, "pointgoal", agent.precision)
    chosen = stop_rule(samples.trajectories, samples.critic, samples.best, ac.stop_threshold, ac.stop_top_k)
    return state, chosen, samples
