"""Trajectory-tracking MPC on a unicycle model, in JAX (jittable, vmappable).

As NavDP's benchmark controller: horizon 15 at 0.1 s, cost sum_k |x_k - ref_k|_Q^2 +
|u_k|_R^2 with Q = diag(10, 10, 0), R = diag(0.02, 0.15), v in [0, 0.5] m/s, w in
[-0.5, 0.5] rad/s. Where NavDP calls IPOPT, this solves the problem with a fixed number
of Gauss-Newton iterations, each a box-constrained QP solved by projected Newton steps
(Bertsekas) with a small fixed line search, warm started from the previous solution
(plus two turning starts, see ``solve``). A reference whose far end lies behind the base (more
than ``turn_in_place_deg`` off its heading) is out of the horizon's reach: the base turns on the
spot toward it first.

The reference is the planned path (NavDP trajectory: cumulative (x, y) waypoints in the
robot frame at replan time, stored in the world frame) resampled by arc length from the
robot's projection onto it, ``v_max * dt`` apart, clamped at the path's end (so the base
slows down and stops there).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp

_ALPHAS = (1.0, 0.5, 0.25, 0.1)


@dataclasses.dataclass(frozen=True)
class MPCConfig:
    horizon: int = 15
    dt: float = 0.1
    q: tuple[float, float, float] = (10.0, 10.0, 0.0)
    r: tuple[float, float] = (0.02, 0.15)
    v_min: float = 0.0
    v_max: float = 0.5
    w_max: float = 0.5
    gn_iters: int = 3
    qp_iters: int = 4
    unroll: bool = False  # unroll the Gauss-Newton and QP loops (no device loops: fewer syncs on a GPU)
    # turn on the spot while the reference's far end lies more than this many degrees off the heading
    # (None: never); the horizon turns at most w_max * horizon * dt (0.75 rad), so behind that the
    # position cost has no descent and the solution would be to stand still
    turn_in_place_deg: float | None = 100.0

    @property
    def lower(self) -> jax.Array:
        return jnp.array([self.v_min, -self.w_max])

    @property
    def upper(self) -> jax.Array:
        return jnp.array([self.v_max, self.w_max])


def rollout(x0: jax.Array, u: jax.Array, dt: float) -> jax.Array:
    """States x_1..x_N (N, 3) of the Euler-discretised unicycle from x0 = (x, y, yaw)."""
    def f(x, uk):
        nx = x + dt * jnp.stack([uk[0] * jnp.cos(x[2]), uk[0] * jnp.sin(x[2]), uk[1]])
        return nx, nx

    return jax.lax.scan(f, x0, u, unroll=True)[1]


def _residual(cfg: MPCConfig, x0, ref, u_flat):
    u = u_flat.reshape(cfg.horizon, 2)
    err = (rollout(x0, u, cfg.dt) - ref) * jnp.sqrt(jnp.asarray(cfg.q))
    return jnp.concatenate([err.ravel(), (u * jnp.sqrt(jnp.asarray(cfg.r))).ravel()])


def _box_qp(h, g, lo, hi, iters: int, unroll: bool = False):
    """Approximately minimises 0.5 d'Hd + g'd over lo <= d <= hi (projected Newton)."""
    n = g.shape[0]
    quad = lambda d: 0.5 * d @ h @ d + g @ d

    def body(d, _):
        grad = h @ d + g
        clamped = ((d <= lo + 1e-9) & (grad > 0)) | ((d >= hi - 1e-9) & (grad < 0))
        free = ~clamped
        hm = jnp.where(free[:, None] & free[None, :], h, jnp.eye(n))
        rhs = jnp.where(free, -(g + h @ jnp.where(free, 0.0, d)), d)
        target = jnp.linalg.solve(hm, rhs)
        cands = jnp.stack([jnp.clip(d + a * (target - d), lo, hi) for a in _ALPHAS] + [d])
        return cands[jnp.argmin(jax.vmap(quad)(cands))], None

    return jax.lax.scan(body, jnp.clip(jnp.zeros(n), lo, hi), None, length=iters, unroll=unroll)[0]


def _gauss_newton(cfg: MPCConfig, x0, ref, u0):
    lo, hi = jnp.tile(cfg.lower, cfg.horizon), jnp.tile(cfg.upper, cfg.horizon)
    res = lambda u: _residual(cfg, x0, ref, u)
    cost = lambda u: jnp.sum(res(u) ** 2)

    def step(u, _):
        r, jac = res(u), jax.jacfwd(res)(u)
        d = _box_qp(jac.T @ jac + 1e-6 * jnp.eye(u.shape[0]), jac.T @ r, lo - u, hi - u, cfg.qp_iters, cfg.unroll)
        cands = jnp.stack([u + a * d for a in _ALPHAS] + [u])
        return cands[jnp.argmin(jax.vmap(cost)(cands))], None

    u = jax.lax.scan(step, jnp.clip(u0.ravel(), lo, hi), None, length=cfg.gn_iters, unroll=cfg.unroll)[0]
    return u.reshape(cfg.horizon, 2), cost(u)


def solve(cfg: MPCConfig, x0: jax.Array, ref: jax.Array, u_init: jax.Array) -> jax.Array:
    """Optimal controls (N, 2) = (v, w) tracking ``ref`` (N, 3) from state ``x0``.

    Starts from ``u_init`` and from half speed turning left and right (at v = 0 the cost
    has no gradient in w, so a single start from rest would never turn); keeps the best.
    """
    turn = jnp.array([[0.5 * cfg.v_max, cfg.w_max], [0.5 * cfg.v_max, -cfg.w_max]])
    starts = jnp.concatenate([u_init[None], jnp.broadcast_to(turn[:, None], (2, cfg.horizon, 2))])
    u, c = jax.vmap(lambda u0: _gauss_newton(cfg, x0, ref, u0))(starts)
    return u[jnp.argmin(c)]


def shift(u: jax.Array) -> jax.Array:
    """Warm start for the next tick: the solution advanced by one step."""
    return jnp.concatenate([u[1:], u[-1:]])


def path_reference(path: jax.Array, pos: jax.Array, cfg: MPCConfig) -> jax.Array:
    """Reference (N, 3) along the polyline ``path`` (P, 2) from the projection of ``pos``."""
    a, seg = path[:-1], path[1:] - path[:-1]
    seg_len = jnp.linalg.norm(seg, axis=-1)
    t = jnp.clip(jnp.sum((pos - a) * seg, -1) / jnp.maximum(seg_len ** 2, 1e-12), 0.0, 1.0)
    dist = jnp.linalg.norm(a + t[:, None] * seg - pos, axis=-1)
    cum = jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg_len)])
    i = jnp.argmin(dist)
    s = cum[i] + t[i] * seg_len[i] + cfg.v_max * cfg.dt * jnp.arange(1, cfg.horizon + 1)
    s = jnp.minimum(s, cum[-1])
    xy = jnp.stack([jnp.interp(s, cum, path[:, k]) for k in range(2)], -1)
    return jnp.concatenate([xy, jnp.zeros((cfg.horizon, 1))], -1)


def trajectory_to_path(traj: jax.Array, pose: jax.Array) -> jax.Array:
    """World polyline (T+1, 2): the robot's position, then the robot-frame waypoints ``traj`` (T, >=2)."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    x, y = traj[:, 0], traj[:, 1]
    pts = jnp.stack([pose[0] + c * x - s * y, pose[1] + s * x + c * y], -1)
    return jnp.concatenate([pose[None, :2], pts])


def control(cfg: MPCConfig, path: jax.Array, pose: jax.Array, u_prev: jax.Array) -> jax.Array:
    """Controls (N, 2) tracking ``path`` from ``pose``, warm started from ``u_prev`` (N, 2); a turn on
    the spot toward the reference's far end while it lies behind (``turn_in_place_deg``)."""
    ref = path_reference(path, pose[:2], cfg)
    u = solve(cfg, pose, ref, shift(u_prev))
    if cfg.turn_in_place_deg is None:
        return u
    d = ref[-1, :2] - pose[:2]
    bearing = jnp.angle(jnp.exp(1j * (jnp.arctan2(d[1], d[0]) - pose[2])))
    behind = (jnp.abs(bearing) > jnp.radians(cfg.turn_in_place_deg)) & (jnp.linalg.norm(d) > 1e-3)
    turn = jnp.broadcast_to(jnp.stack([jnp.zeros(()), jnp.where(bearing < 0, -cfg.w_max, cfg.w_max)]), u.shape)
    return jnp.where(behind, turn, u)
