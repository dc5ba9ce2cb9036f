"""The GRPO trajectory reward: candidates scored against the current depth image.

A local occupancy grid is built from the depth image alone (no simulator state), so the
reward is in-graph and jittable. Robot frame: x forward, y left, origin at the robot's base
(the frame of the trajectories and the goal); the camera sits ``camera_x`` ahead of it.
The goal g scored against is the true one in the robot frame (the env's ``Observation.target``),
not the policy's clipped input goal (x in [0, 10]): scored against that, a candidate that stays
put would earn the success bonus whenever the goal is right behind the robot.
Grid cell (i, j) covers x in [x_min + i res, x_min + (i + 1) res), likewise j for y.
"""
from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

TERMS = ("success", "progress", "collision", "inflated", "distance", "smoothness", "zigzag")


@dataclass(frozen=True)
class RewardConfig:
    """Reward weights, grid and camera.

    The camera defaults are NavDP's padded 224x224 layout of the 640x360 Dingo camera
    (fx = fy = 476.6, cx = 320, cy = 180) resized by 224/640 and padded by 49 rows on top.
    Pixel (row v, column u) has its centre at (u + 0.5, v + 0.5) in the intrinsics' units.
    """

    w_success: float = 10.0
    w_progress: float = 3.0
    w_collision: float = -5.0
    w_inflated: float = -1.0
    w_distance: float = -0.1
    w_smoothness: float = -0.1
    w_zigzag: float = -0.05
    success_radius: float = 0.3
    resolution: float = 0.05
    x_min: float = 0.0
    x_max: float = 6.4
    y_min: float = -3.2
    y_max: float = 3.2
    obstacle_min_height: float = 0.05
    obstacle_max_height: float = 0.5
    inflation_radius: float = 0.3
    fx: float = 476.6 * 0.35
    fy: float = 476.6 * 0.35
    cx: float = 112.0
    cy: float = 63.0 + 49.0
    camera_height: float = 0.3  # m above the floor (mjx_envs.robot.DINGO.cam_z)
    camera_x: float = 0.3  # m ahead of the robot's origin (mjx_envs.robot.DINGO.cam_x)

    @property
    def grid_shape(self) -> tuple[int, int]:
        nx = round((self.x_max - self.x_min) / self.resolution)
        ny = round((self.y_max - self.y_min) / self.resolution)
        return nx, ny


def disc_offsets(radius_cells: float) -> np.ndarray:
    """(M, 2) integer offsets (di, dj) with di^2 + dj^2 <= radius_cells^2 (1e-6 slack)."""
    r = int(np.floor(radius_cells + 1e-6))
    di, dj = np.meshgrid(np.arange(-r, r + 1), np.arange(-r, r + 1), indexing="ij")
    inside = di**2 + dj**2 <= radius_cells**2 + 1e-6
    return np.stack([di[inside], dj[inside]], axis=-1)


def _disc_kernel(radius_cells: float) -> np.ndarray:
    off = disc_offsets(radius_cells)
    r = int(np.abs(off).max(initial=0))
    k = np.zeros((2 * r + 1, 2 * r + 1), np.float32)
    k[off[:, 0] + r, off[:, 1] + r] = 1.0
    return k


def dilate(grid: jax.Array, radius_cells: float) -> jax.Array:
    """Exact disc dilation of a bool grid (NX, NY): a cell is set when a set cell lies
    within radius_cells (centre to centre). A 0/1 convolution, exact in float32."""
    k = _disc_kernel(radius_cells)
    out = jax.lax.conv_general_dilated(
        grid.astype(jnp.float32)[None, None],
        jnp.asarray(k)[None, None],
        window_strides=(1, 1),
        padding="SAME",
        precision=jax.lax.Precision.HIGHEST,
    )
    return out[0, 0] > 0.5


def cell_index(xy: jax.Array, cfg: RewardConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Grid indices (i, j) of points xy (..., 2) and whether they fall inside the grid."""
    nx, ny = cfg.grid_shape
    i = jnp.floor((xy[..., 0] - cfg.x_min) / cfg.resolution).astype(jnp.int32)
    j = jnp.floor((xy[..., 1] - cfg.y_min) / cfg.resolution).astype(jnp.int32)
    inside = (i >= 0) & (i < nx) & (j >= 0) & (j < ny)
    return i, j, inside


def occupancy_grids(depth: jax.Array, cfg: RewardConfig) -> tuple[jax.Array, jax.Array]:
    """Occupancy and inflated occupancy from one depth image.

    Args:
      depth: (H, W) or (H, W, 1) z-depth in metres; 0 marks an invalid pixel.
    Returns:
      occ, infl: (NX, NY) bool. Unobserved cells are free.
    """
    if depth.ndim == 3:
        depth = depth[..., 0]
    h, w = depth.shape
    v, u = jnp.meshgrid(jnp.arange(h) + 0.5, jnp.arange(w) + 0.5, indexing="ij")
    x = depth + cfg.camera_x
    y = -(u - cfg.cx) * depth / cfg.fx
    height = cfg.camera_height - (v - cfg.cy) * depth / cfg.fy
    i, j, inside = cell_index(jnp.stack([x, y], axis=-1), cfg)
    obstacle = (
        (depth > 0)
        & inside
        & (height >= cfg.obstacle_min_height)
        & (height <= cfg.obstacle_max_height)
    )
    nx, ny = cfg.grid_shape
    flat = jnp.where(obstacle, i * ny + j, nx * ny)  # invalid points go to a dump cell
    occ = jnp.zeros(nx * ny + 1, bool).at[flat.ravel()].set(True)[:-1].reshape(nx, ny)
    return occ, dilate(occ, cfg.inflation_radius / cfg.resolution)


def lookup(grid: jax.Array, xy: jax.Array, cfg: RewardConfig) -> jax.Array:
    """grid (NX, NY) bool at points xy (..., 2); points outside the grid are free."""
    nx, ny = cfg.grid_shape
    i, j, inside = cell_index(xy, cfg)
    return grid[jnp.clip(i, 0, nx - 1), jnp.clip(j, 0, ny - 1)] & inside


def _trajectory_terms(p, goal, occ, infl, cfg):
    """Weighted terms of one trajectory p (H, 2) towards goal (2,).

    Zig-zag compares jnp.sign of consecutive lateral steps, so a zero step next to a
    non-zero one counts as a change; a straight line (all steps zero) counts none.
    """
    final = jnp.linalg.norm(p[-1] - goal)
    steps = p[1:] - p[:-1]  # (H-1, 2)
    sgn = jnp.sign(steps[:, 1])
    h_minus_1 = p.shape[0] - 1
    return {
        "success": cfg.w_success * (final < cfg.success_radius),
        "progress": cfg.w_progress * jnp.maximum(0.0, jnp.linalg.norm(goal) - final),
        "collision": cfg.w_collision * lookup(occ, p, cfg).mean(),
        "inflated": cfg.w_inflated * lookup(infl, p, cfg).mean(),
        "distance": cfg.w_distance * final,
        "smoothness": cfg.w_smoothness * jnp.linalg.norm(steps, axis=-1).sum() / h_minus_1,
        "zigzag": cfg.w_zigzag * (sgn[1:] != sgn[:-1]).sum() / h_minus_1,
    }


def reward_terms(traj_xy, goal_xy, occ, infl, cfg: RewardConfig) -> dict[str, jax.Array]:
    """Weighted reward terms of G candidates (they sum to the reward).

    Args:
      traj_xy: (G, H, 2) waypoints p_1..p_H; p_0 is the robot at the origin.
      goal_xy: (2,) goal (extra trailing entries, e.g. NavDP's (x, y, 1), are ignored).
      occ, infl: (NX, NY) bool grids from `occupancy_grids`.
    Returns:
      dict of (G,) float32 arrays keyed by TERMS.
    """
    goal = jnp.asarray(goal_xy, jnp.float32)[:2]
    terms = jax.vmap(lambda p: _trajectory_terms(p, goal, occ, infl, cfg))(
        jnp.asarray(traj_xy, jnp.float32)
    )
    return {k: v.astype(jnp.float32) for k, v in terms.items()}


def total(terms: dict[str, jax.Array]) -> jax.Array:
    """The reward: the sum of the weighted terms."""
    return sum(terms[k] for k in TERMS)


def group_reward(traj_xy, goal_xy, depth, cfg: RewardConfig) -> jax.Array:
    """Reward (G,) of G candidates (G, H, 2) for one observation's depth (H, W[, 1])."""
    return total(reward_terms(traj_xy, goal_xy, *occupancy_grids(depth, cfg), cfg))


def batch_reward_terms(traj_xy, goal_xy, depth, cfg: RewardConfig) -> dict[str, jax.Array]:
    """Terms (B, G) for B observations: traj_xy (B, G, H, 2), goal_xy (B, 2+), depth
    (B, H, W[, 1])."""

    def one(t, g, d):
        return reward_terms(t, g, *occupancy_grids(d, cfg), cfg)

    return jax.vmap(one)(traj_xy, goal_xy, depth)


def batch_group_reward(traj_xy, goal_xy, depth, cfg: RewardConfig) -> jax.Array:
    """Rewards (B, G); arguments as in `batch_reward_terms`."""
    return total(batch_reward_terms(traj_xy, goal_xy, depth, cfg))
