"""Geodesic expert on the free-space grid, emitting NavDP-format trajectories (jittable).

``plan`` computes, once per episode, the geodesic distance field to the goal over the
grid (8-connected, relaxed to convergence in JAX): occupied cells are blocked, cells
within the robot's radius (capsule half-length) of an obstacle cost ``inflated_cost`` times more and a band of
``clearance`` metres beyond costs ``clearance_cost`` times more, so paths keep clear of
obstacles but a base that starts close to one can still leave. ``act`` descends the
field from the robot's cell, smooths the cell path and resamples it every ``spacing``
metres into 24 cumulative waypoints (x, y, 0) in the robot frame (NavDP's
``cumsum(actions / 4)`` layout; the path ends at the goal, later points repeat it). When
the path starts more than ``max_turn`` away from the heading, it emits NavDP's turning
trajectory (waypoints towards a point 1 m to that side), which the MPC turns on the spot to;
within ``stop_dist`` of the goal it emits all zeros (stay).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import scipy.ndimage as ndi
from flax import struct

_NBRS = np.array([(-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1)], np.int32)


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    waypoints: int = 24
    spacing: float = 0.2  # m between waypoints
    descent: int = 96  # grid cells followed per tick (>= waypoints * spacing / resolution)
    smooth: int = 5  # moving-average window over the cell path
    max_turn: float = 1.4  # rad
    turn_dist: float = 0.3  # m: only a path reaching farther than this can call for a turn
    stop_dist: float = 0.15  # m: a path shorter than this gives the all-zero (stay) trajectory
    radius: float = 0.35  # m: the base's capsule reaches this far from its centre
    inflated_cost: float = 20.0
    clearance: float = 0.3  # m
    clearance_cost: float = 3.0
    relax_chunk: int = 16  # relaxation sweeps between convergence checks


@struct.dataclass
class Plan:
    dist: jax.Array  # (NX, NY) geodesic distance to the goal, m (inf where unreachable)
    origin: jax.Array  # (2,) world (x, y) of cell [0, 0]'s lower corner
    resolution: jax.Array  # () m per cell
    goal: jax.Array  # (2,)


def _shift(a, di: int, dj: int, fill):
    """``out[i, j] = a[i + di, j + dj]``, ``fill`` outside."""
    p = jnp.pad(a, 1, constant_values=fill)
    return p[1 + di: 1 + di + a.shape[0], 1 + dj: 1 + dj + a.shape[1]]


def _dilate(mask, cells: int):
    for _ in range(cells):
        mask = mask | jnp.any(jnp.stack([_shift(mask, int(di), int(dj), False) for di, dj in _NBRS]), 0)
    return mask


def cell_cost(occupied, inflated, resolution: float, cfg: ExpertConfig = ExpertConfig()):
    """Per-cell traversal cost: inf on obstacles, penalties near them, 1 elsewhere."""
    band = _dilate(inflated, int(np.ceil(cfg.clearance / resolution)))
    cost = jnp.where(band, cfg.clearance_cost, 1.0)
    cost = jnp.where(inflated, cfg.inflated_cost, cost)
    return jnp.where(occupied, jnp.inf, cost)


def distance_field(cost, goal_ij, resolution, chunk: int = 16):
    """Geodesic (cost-weighted, 8-connected) distance to cell ``goal_ij`` by relaxation."""
    steps = [(int(di), int(dj), float(np.hypot(di, dj))) for di, dj in _NBRS]
    dist = jnp.full(cost.shape, jnp.inf).at[goal_ij[0], goal_ij[1]].set(0.0)

    def relax(d, _):
        best = d
        for di, dj, length in steps:
            edge = 0.5 * length * resolution * (cost + _shift(cost, di, dj, jnp.inf))
            best = jnp.minimum(best, _shift(d, di, dj, jnp.inf) + edge)
        return jnp.where(jnp.isfinite(cost), best, jnp.inf), None

    def body(c):
        d, _ = c
        nd = jax.lax.scan(relax, d, None, length=chunk)[0]
        return nd, jnp.any(nd != d)

    return jax.lax.while_loop(lambda c: c[1], body, (dist, jnp.bool_(True)))[0]


def to_cell(xy, origin, resolution, shape):
    ij = jnp.floor((xy - origin) / resolution).astype(jnp.int32)
    return jnp.clip(ij, 0, jnp.asarray(shape) - 1)


def plan(occupied, inflated, origin, resolution, goal, cfg: ExpertConfig = ExpertConfig()) -> Plan:
    """Distance field to ``goal`` (2,) on a grid whose cell [i, j] covers x = origin_x + i * res."""
    origin = jnp.asarray(origin, jnp.float32)
    cost = cell_cost(occupied, inflated, float(resolution), cfg)
    ij = to_cell(goal, origin, resolution, cost.shape)
    dist = distance_field(cost.at[ij[0], ij[1]].set(1.0), ij, resolution, cfg.relax_chunk)
    return Plan(dist, origin, jnp.float32(resolution), jnp.asarray(goal, jnp.float32))


def _descend(dist, ij, steps: int):
    shape = jnp.asarray(dist.shape)

    def f(c, _):
        nb = jnp.clip(c + _NBRS, 0, shape - 1)
        vals = dist[nb[:, 0], nb[:, 1]]
        k = jnp.argmin(vals)
        nxt = jnp.where(vals[k] < dist[c[0], c[1]], nb[k], c)
        return nxt, nxt

    return jax.lax.scan(f, ij, None, length=steps)[1]


def _resample(points, spacing: float, n: int):
    seg = jnp.linalg.norm(points[1:] - points[:-1], axis=-1)
    cum = jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg)])
    s = jnp.minimum(spacing * jnp.arange(1, n + 1), cum[-1])
    return jnp.stack([jnp.interp(s, cum, points[:, k]) for k in range(2)], -1)


def world_path(p: Plan, pose, cfg: ExpertConfig = ExpertConfig()) -> jax.Array:
    """Smoothed world polyline (descent + 1, 2) from the robot down the distance field."""
    pos = pose[:2]
    cells = _descend(p.dist, to_cell(pos, p.origin, p.resolution, p.dist.shape), cfg.descent)
    pts = p.origin + (cells + 0.5) * p.resolution
    at_goal = p.dist[cells[:, 0], cells[:, 1]] <= 0.0
    pts = jnp.where(at_goal[:, None], p.goal, pts)
    pts = jnp.concatenate([pos[None], pts])
    k = cfg.smooth
    padded = jnp.concatenate([jnp.repeat(pts[:1], k // 2, 0), pts, jnp.repeat(pts[-1:], k // 2, 0)])
    smooth = jax.vmap(lambda i: jax.lax.dynamic_slice_in_dim(padded, i, k).mean(0))(jnp.arange(pts.shape[0]))
    return jnp.concatenate([pos[None], smooth[1:-1], pts[-1:]])


def act(p: Plan, pose, cfg: ExpertConfig = ExpertConfig()) -> jax.Array:
    """NavDP trajectory (waypoints, 3) in the robot frame at ``pose`` = (x, y, yaw)."""
    pts = _resample(world_path(p, pose, cfg), cfg.spacing, cfg.waypoints)
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    d = pts - pose[:2]
    local = jnp.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)
    ahead = local[min(2, cfg.waypoints - 1)]
    angle = jnp.arctan2(ahead[1], ahead[0])
    side = jnp.where(angle >= 0, 1.0, -1.0) * jnp.linspace(1.0 / cfg.waypoints, 1.0, cfg.waypoints)
    turn = jnp.stack([jnp.zeros(cfg.waypoints), side], -1)
    reach = jnp.linalg.norm(local[-1])
    local = jnp.where((jnp.abs(angle) > cfg.max_turn) & (reach > cfg.turn_dist), turn, local)
    local = jnp.where(reach < cfg.stop_dist, 0.0, local)
    return jnp.concatenate([local, jnp.zeros((cfg.waypoints, 1))], -1)


def inflate(occupied, radius: float, resolution: float) -> np.ndarray:
    """Cells (..., NX, NY) within ``radius`` of an occupied one (NumPy)."""
    occ = np.asarray(occupied, bool)
    if occ.ndim > 2:
        return np.stack([inflate(o, radius, resolution) for o in occ])
    return ndi.distance_transform_edt(~occ) * resolution <= radius


def plan_grid(grid, goal, cfg: ExpertConfig = ExpertConfig()) -> Plan:
    """``plan`` on a ``scene.grid.Grid`` (its ``occupied`` cells, inflated by ``cfg.radius``),
    unbatched or stacked (``stack_grids``) with goals (..., 2)."""
    fn = lambda o, i, org, g: plan(o, i, org, grid.resolution, g, cfg)
    for _ in range(jnp.ndim(goal) - 1):
        fn = jax.vmap(fn)
    inflated = inflate(grid.occupied, cfg.radius, grid.resolution)
    return fn(jnp.asarray(grid.occupied), jnp.asarray(inflated), jnp.asarray(grid.origin, jnp.float32),
              jnp.asarray(goal, jnp.float32))


def stack_grids(grids):
    """Grids of one resolution stacked on a leading axis, padded (occupied) to the largest shape."""
    shape = np.max([g.occupied.shape for g in grids], axis=0)
    pad = lambda a: np.pad(a, [(0, shape[0] - a.shape[0]), (0, shape[1] - a.shape[1])], constant_values=True)
    return grids[0].replace(occupied=np.stack([pad(g.occupied) for g in grids]),
                            inflated=np.stack([pad(g.inflated) for g in grids]),
                            origin=np.stack([g.origin for g in grids]))
