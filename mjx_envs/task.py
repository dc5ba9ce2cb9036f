"""PointGoal navigation: NavDP observations, MPC tracking of planned trajectories, MJX physics.

``PointGoal.reset(key, scene, episode)`` and ``PointGoal.step(state, trajectory)`` are
pure and single-instance; batch them with ``wrappers.VmapWrapper``. They compose
``init`` / ``advance`` (no rendering) with ``observe`` (one render), which lets the
auto-reset wrapper render once per tick. One step is one policy tick: the trajectory
(24, 3), NavDP's cumulative robot-frame waypoints, is stored in the world frame and
tracked by the MPC (one solve per ``control_dt``, each held for the physics substeps of
that period) until the next step brings a new one.

Episodes end on arrival (closer than ``arrive_dist`` and slower than ``arrive_speed``),
timeout, being stuck (moved less than ``stuck_dist`` in ``stuck_time``), a non-finite
trajectory or state (a failed episode, the env freezes at its last finite state), or,
with ``terminate_on_collision``, a collision. Success: final distance < ``success_dist``
(never after a non-finite input or a terminating collision). A done state is frozen:
further steps return it unchanged.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
from flax import struct
from mujoco import mjx

from mjx_envs import camera, mpc
from mjx_envs.robot import DINGO, Physics, RobotSpec, body_velocity, camera_pose
from mjx_envs.scene.core import Scene
from mjx_envs.scene.episodes import Episodes as Episode  # one episode: start (3,), goal (2,), geodesic ()

NUM_WAYPOINTS = 24


@dataclasses.dataclass(frozen=True)
class PointGoalConfig:
    tick: float = 0.1  # s per policy step (10 Hz)
    control_dt: float = 0.1  # s per MPC solve; tick must be a multiple
    max_time: float = 120.0  # s
    arrive_dist: float = 1.0
    arrive_speed: float = 0.1  # m/s; also |w| below 2x this in rad/s
    success_dist: float = 1.5
    stuck_time: float = 15.0  # s
    stuck_dist: float = 0.3  # m
    terminate_on_collision: bool = False
    memory: int = 8  # RGB frames in the observation
    depth_min: float = 0.1
    depth_max: float = 5.0
    goal_clip: tuple[float, float] = (10.0, 10.0)  # x in [0, X], y in [-Y, Y]
    camera: camera.CameraConfig = camera.CameraConfig()
    mpc: mpc.MPCConfig = mpc.MPCConfig()
    robot: RobotSpec = DINGO

    def __post_init__(self):
        if abs(self.control_dt - self.mpc.dt) > 1e-9:  # the warm start shifts by one MPC step per solve
            raise ValueError(f"control_dt ({self.control_dt}) must equal mpc.dt ({self.mpc.dt})")
        if abs(self.tick / self.control_dt - round(self.tick / self.control_dt)) > 1e-6 or self.tick < self.control_dt:
            raise ValueError(f"tick ({self.tick}) must be a multiple of control_dt ({self.control_dt})")
        steps = self.control_dt / self.robot.timestep
        if abs(steps - round(steps)) > 1e-6 or steps < 0.5:  # else physics time drifts from the MPC's
            raise ValueError(f"control_dt ({self.control_dt}) must be a multiple of robot.timestep "
                             f"({self.robot.timestep})")

    @property
    def controls_per_tick(self) -> int:
        return round(self.tick / self.control_dt)


@struct.dataclass
class Observation:
    """NavDP's point-goal input for one env.

    Frames are kept as uint8, as NavDP's agent receives camera images (it feeds RGB / 255);
    ``rgb`` gives them in NavDP's float layout.
    """

    frames: jax.Array  # (memory, 224, 224, 3) uint8, oldest first, zero frames in front
    depth: jax.Array  # (224, 224, 1) metres, 0 outside [depth_min, depth_max]
    goal: jax.Array  # (3,) (x, y, 1) robot frame, x forward, clipped: the policy's input
    target: jax.Array  # (2,) the goal's (x, y) in the robot frame, unclipped: what rewards score against

    @property
    def rgb(self) -> jax.Array:
        """(..., memory, 224, 224, 3) float32 in [0, 1]."""
        return self.frames.astype(jnp.float32) / 255.0


@struct.dataclass
class EnvState:
    """One env: its scene and episode, the physics, the observation and the episode's tallies."""

    scene: Scene
    episode: Episode
    data: mjx.Data
    obs: Observation
    path: jax.Array  # (25, 2) world polyline being tracked
    controls: jax.Array  # (horizon, 2) last MPC solution (warm start)
    steps: jax.Array  # policy ticks so far
    path_length: jax.Array
    collisions: jax.Array  # contact onsets
    contact_ticks: jax.Array  # ticks with any robot-obstacle contact
    in_contact: jax.Array
    anchor: jax.Array  # (2,) position at the last move of more than stuck_dist
    anchor_step: jax.Array
    done: jax.Array
    success: jax.Array
    reason: jax.Array  # 0 running, then the REASONS index
    rng: jax.Array  # the key ``reset`` was given

    @property
    def pose(self) -> jax.Array:
        return self.data.qpos[..., :3]


REASONS = ("running", "invalid", "collision", "arrived", "stuck", "timeout")  # by priority


def robot_frame(xy, pose) -> jax.Array:
    """World point ``xy`` (2,) in the frame of ``pose`` = (x, y, yaw): x forward, y left."""
    d = xy - pose[:2]
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    return jnp.stack([c * d[0] + s * d[1], -s * d[0] + c * d[1]])


def goal_in_robot_frame(goal_xy, pose, clip=(10.0, 10.0)) -> jax.Array:
    """NavDP point goal (x, y, 1): ``goal_xy`` in the frame of ``pose``, clipped."""
    x, y = robot_frame(goal_xy, pose)
    return jnp.stack([jnp.clip(x, 0.0, clip[0]), jnp.clip(y, -clip[1], clip[1]), jnp.ones_like(x)])


def depth_rule(depth, lo=0.1, hi=5.0) -> jax.Array:
    """NavDP's range rule: depth outside [lo, hi] (and inf / nan) set to 0."""
    ok = jnp.isfinite(depth) & (depth >= lo) & (depth <= hi)
    return jnp.where(ok, depth, 0.0)


def metrics(state: EnvState, tick: float) -> dict[str, jax.Array]:
    """Per-episode metrics (meaningful once ``done``; batched or not): SR, SPL, collisions, path length, time."""
    success = state.success.astype(jnp.float32)
    geo = state.episode.geodesic
    # 0 for a failure even where the geodesic is unknown (NaN); NaN only for a success without one
    spl = jnp.where(state.success, geo / jnp.maximum(jnp.maximum(state.path_length, geo), 1e-6), 0.0)
    return {"success": success, "spl": spl, "collisions": state.collisions.astype(jnp.float32),
            "path_length": state.path_length, "time": (state.steps * tick).astype(jnp.float32),  # not weak-typed
            "distance": jnp.linalg.norm(state.pose[..., :2] - state.episode.goal, axis=-1)}


class PointGoal:
    """The task over one scene family (all its scenes share padded sizes)."""

    def __init__(self, template: Scene, cfg: PointGoalConfig = PointGoalConfig()):
        self.cfg = cfg
        self.physics = Physics.build(template, cfg.robot, cfg.control_dt)

    def render(self, scene: Scene, pose) -> tuple[jax.Array, jax.Array]:
        """NavDP-layout RGB (224, 224, 3) and range-ruled depth (224, 224, 1) at base ``pose``."""
        pos, xmat = camera_pose(pose, self.cfg.robot)
        depth, rgb = camera.render_navdp(scene, pos, xmat, self.cfg.camera)
        return rgb, depth_rule(depth, self.cfg.depth_min, self.cfg.depth_max)[..., None]

    def observe(self, state: EnvState) -> EnvState:
        """Renders at the current pose and pushes the RGB frame into the queue."""
        rgb, depth = self.render(state.scene, state.pose)
        rgb = jnp.round(jnp.clip(rgb, 0.0, 1.0) * 255.0).astype(jnp.uint8)
        frames = jnp.concatenate([state.obs.frames[1:], rgb[None]])
        goal = goal_in_robot_frame(state.episode.goal, state.pose, self.cfg.goal_clip)
        return state.replace(obs=Observation(frames, depth, goal, robot_frame(state.episode.goal, state.pose)))

    def init(self, key: jax.Array, scene: Scene, episode: Episode) -> EnvState:
        """Start-of-episode state with an empty frame queue (no rendering)."""
        cfg = self.cfg
        pose = jnp.asarray(episode.start, jnp.float32)
        size = camera.NAVDP_SIZE
        obs = Observation(jnp.zeros((cfg.memory, size, size, 3), jnp.uint8), jnp.zeros((size, size, 1)), jnp.zeros(3),
                          jnp.zeros(2))
        zero_i, zero_f, false = jnp.int32(0), jnp.float32(0.0), jnp.bool_(False)
        return EnvState(
            scene=scene, episode=episode, data=self.physics.init(pose), obs=obs,
            path=jnp.broadcast_to(pose[:2], (NUM_WAYPOINTS + 1, 2)),
            controls=jnp.zeros((cfg.mpc.horizon, 2)), steps=zero_i, path_length=zero_f,
            collisions=zero_i, contact_ticks=zero_i, in_contact=false, anchor=pose[:2], anchor_step=zero_i,
            done=false, success=false, reason=zero_i, rng=key)

    def reset(self, key: jax.Array, scene: Scene, episode: Episode) -> EnvState:
        return self.observe(self.init(key, scene, episode))

    def step(self, state: EnvState, trajectory: jax.Array) -> EnvState:
        """One policy tick; a done state is returned unchanged."""
        new = self.observe(self.advance(state, trajectory))
        return jax.tree.map(lambda old, nw: jnp.where(state.done, old, nw), state, new)

    def _drive(self, state: EnvState, path):
        """MPC + physics over one tick; returns data, controls and the max contact count."""
        model = self.physics.model_for(state.scene)

        def period(carry, _):
            data, u = carry
            u = mpc.control(self.cfg.mpc, path, data.qpos[:3], u)
            data, n = self.physics.step(model, data, u[0, 0], u[0, 1])
            return (data, u), n

        (data, u), n = jax.lax.scan(period, (state.data, state.controls), None,
                                    length=self.cfg.controls_per_tick)
        return data, u, n.max()

    def advance(self, state: EnvState, trajectory: jax.Array) -> EnvState:
        """Physics, MPC and bookkeeping of one tick, without the new observation."""
        cfg = self.cfg
        traj = jnp.asarray(trajectory, jnp.float32)
        finite_in = jnp.all(jnp.isfinite(traj))
        path = mpc.trajectory_to_path(jnp.where(finite_in, traj, 0.0)[:, :2], state.pose)
        data, controls, ncontact = self._drive(state, path)
        pose = data.qpos[:3]
        valid = finite_in & jnp.all(jnp.isfinite(data.qpos)) & jnp.all(jnp.isfinite(data.qvel))
        data = jax.tree.map(lambda new, old: jnp.where(valid, new, old), data, state.data)
        pose = jnp.where(valid, pose, state.pose)

        steps = state.steps + 1
        contact = ncontact > 0
        onset = contact & ~state.in_contact
        moved = jnp.linalg.norm(pose[:2] - state.anchor) > cfg.stuck_dist
        anchor = jnp.where(moved, pose[:2], state.anchor)
        anchor_step = jnp.where(moved, steps, state.anchor_step)

        dist = jnp.linalg.norm(pose[:2] - state.episode.goal)
        vel = body_velocity(data)
        slow = (jnp.abs(vel[0]) < cfg.arrive_speed) & (jnp.abs(vel[2]) < 2 * cfg.arrive_speed)
        ended = jnp.stack([  # in REASONS order
            ~valid,
            onset & cfg.terminate_on_collision,
            (dist < cfg.arrive_dist) & slow,
            (steps - anchor_step) * cfg.tick >= cfg.stuck_time,
            steps * cfg.tick >= cfg.max_time - 1e-6])
        reason = jnp.where(ended.any(), jnp.argmax(ended) + 1, 0)
        failed = ended[0] | ended[1]
        return state.replace(
            data=data, path=jnp.where(valid, path, state.path), controls=jnp.where(valid, controls, 0.0),
            steps=steps, path_length=state.path_length + jnp.linalg.norm(pose[:2] - state.pose[:2]),
            collisions=state.collisions + onset, contact_ticks=state.contact_ticks + contact, in_contact=contact,
            anchor=anchor, anchor_step=anchor_step, done=ended.any(),
            success=ended.any() & (dist < cfg.success_dist) & ~failed, reason=reason.astype(jnp.int32))
