"""PointGoal task: observation layout, expert episodes, NaN actions, collisions, auto-reset, CLI."""
import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_envs import expert
from mjx_envs.__main__ import main
from mjx_envs.camera import NAVDP_HEIGHT, NAVDP_SIZE
from mjx_envs.scene import episodes
from mjx_envs.scene.core import stack_scenes
from mjx_envs.scene.episodes import stack_episodes
from mjx_envs.scene.families import make_scene
from mjx_envs.scene.grid import occupancy
from mjx_envs.robot import DINGO
from mjx_envs.task import REASONS, PointGoal, PointGoalConfig, goal_in_robot_frame, robot_frame
from mjx_envs.task import metrics as task_metrics
from mjx_envs.wrappers import AutoResetWrapper, VmapWrapper

TICKS = 220
AHEAD = jnp.stack([jnp.linspace(0.25, 6.0, 24), jnp.zeros(24), jnp.zeros(24)], -1)
SPECS = ["cluttered-easy:0", "cluttered-easy:1"]


def short_episode(grid, seed):
    """A reachable pair 4-6 m apart (the family's own pairs are 10-30 m: too long for CPU tests)."""
    return jax.tree.map(lambda x: x[0], episodes.sample(grid, np.random.default_rng(seed), 1, 4.0, 6.0))


def facing_wall(grid):
    """A pose 1.6 m from the arena's +x wall (inner face x = 15), facing it, with free cells between."""
    for y in np.linspace(-12.0, 12.0, 49):
        if grid.is_free(np.stack([np.linspace(13.4, 14.6, 13), np.full(13, y)], -1)).all():
            return np.array([13.4, y, 0.0], np.float32)
    raise AssertionError("no free approach to the wall")


@pytest.fixture(scope="module")
def setup():
    """Two envs, each in its own cluttered scene, auto-reset from a one-episode pool; one compiled rollout."""
    scenes, _ = zip(*(make_scene(spec, n_episodes=1) for spec in SPECS))
    grids = [occupancy(sc) for sc in scenes]
    env = PointGoal(scenes[0], PointGoalConfig(max_time=30.0, stuck_time=8.0))
    venv = VmapWrapper(AutoResetWrapper(env))
    eps = stack_episodes([short_episode(g, k) for k, g in enumerate(grids)])
    plans = expert.plan_grid(expert.stack_grids(grids), eps.goal)
    walls = np.stack([facing_wall(g) for g in grids])
    scenes = stack_scenes(scenes)
    reset = jax.jit(lambda key, pools: venv.reset(jax.random.split(key, 2), scenes, pools))

    @jax.jit
    def rollout(states, nan_env, straight):
        """Expert (or straight-ahead) trajectories; envs in ``nan_env`` get NaNs at tick 3."""
        def tick(s, t):
            traj = jnp.where(straight[:, None, None], AHEAD, jax.vmap(expert.act)(plans, s.env.pose))
            traj = jnp.where(((t == 3) & nan_env)[:, None, None], jnp.nan, traj)
            s = venv.step(s, traj)
            return s, (s.env.pose, s.obs.frames[:, -2:], s.ended, s.finished, s.env.collisions)

        return jax.lax.scan(tick, states, jnp.arange(TICKS))[1]

    pools = jax.tree.map(lambda x: x[:, None], eps)  # (B, E = 1)
    return env, eps, pools, walls, reset, rollout


def test_observation_layout(setup):
    _, eps, pools, _, reset, _ = setup
    obs = jax.tree.map(lambda x: np.asarray(x[0]), reset(jax.random.PRNGKey(0), pools).obs)
    assert obs.rgb.shape == (8, NAVDP_SIZE, NAVDP_SIZE, 3) and obs.depth.shape == (NAVDP_SIZE, NAVDP_SIZE, 1)
    assert np.all(obs.rgb[:-1] == 0) and obs.rgb[-1].max() > 0.1  # queue fills from the back
    assert 0.0 <= obs.rgb.min() and obs.rgb.max() <= 1.0
    top = (NAVDP_SIZE - NAVDP_HEIGHT) // 2
    assert np.all(obs.rgb[-1, :top] == 0) and np.all(obs.rgb[-1, top + NAVDP_HEIGHT:] == 0)
    d = obs.depth[top:top + NAVDP_HEIGHT, :, 0]
    assert np.all((d == 0) | ((d >= 0.1) & (d <= 5.0))) and (d == 0).any() and (d > 0).mean() > 0.3
    start, goal = np.asarray(eps.start[0]), np.asarray(eps.goal[0])
    c, s = np.cos(start[2]), np.sin(start[2])
    d = goal - start[:2]
    expect = [np.clip(c * d[0] + s * d[1], 0, 10), np.clip(-s * d[0] + c * d[1], -10, 10), 1.0]
    np.testing.assert_allclose(obs.goal, expect, atol=1e-4)
    np.testing.assert_allclose(obs.target, [c * d[0] + s * d[1], -s * d[0] + c * d[1]], atol=1e-4)  # unclipped
    g = goal_in_robot_frame(jnp.array([20.0, -20.0]), jnp.array([0.0, 0.0, np.pi / 2]))
    np.testing.assert_allclose(g, [0.0, -10.0, 1.0], atol=1e-5)  # behind: x clipped to 0, y to -10
    np.testing.assert_allclose(robot_frame(jnp.array([20.0, -20.0]), jnp.array([0.0, 0.0, np.pi / 2])),
                               [-20.0, -20.0], atol=1e-5)
    g = goal_in_robot_frame(jnp.array([1.0, 3.0]), jnp.array([1.0, 1.0, np.pi / 2]))
    np.testing.assert_allclose(g, [2.0, 0.0, 1.0], atol=1e-5)


def test_expert_episodes_nan_action_and_auto_reset(setup):
    """Env 0 (NaN trajectory at tick 3) fails and restarts; env 1, another scene, reaches its goal."""
    env, eps, pools, _, reset, rollout = setup
    poses, frames, ended, finished, _ = jax.tree.map(
        np.asarray, rollout(reset(jax.random.PRNGKey(0), pools), jnp.array([True, False]), jnp.array([False, False])))
    assert np.all(np.isfinite(poses)) and np.all(np.isfinite(frames))
    assert ended[3, 0] and REASONS[finished["reason"][3, 0]] == "invalid" and finished["success"][3, 0] == 0
    np.testing.assert_allclose(poses[3, 0], eps.start[0], atol=1e-6)  # restarted at its episode's start
    assert np.all(frames[3, 0, 0] == 0) and frames[3, 0, 1].max() > 0  # with a fresh frame queue
    t = int(np.argmax(ended[:, 1]))
    assert ended[t, 1] and REASONS[finished["reason"][t, 1]] == "arrived" and finished["success"][t, 1] == 1
    assert finished["spl"][t, 1] > 0.75 and finished["collisions"][t, 1] == 0 and finished["distance"][t, 1] < 1.0
    assert abs(finished["time"][t, 1] - (t + 1) * env.cfg.tick) < 1e-4
    # the frame queue shifts by one per tick
    np.testing.assert_array_equal(frames[5, 1, 0], frames[4, 1, 1])
    assert not np.array_equal(frames[5, 1, 1], frames[4, 1, 1])


def test_contacts_and_stuck_driving_into_wall(setup):
    _, _, pools, walls, reset, rollout = setup
    pools = pools.replace(start=jnp.asarray(walls)[:, None])
    poses, _, ended, finished, collisions = jax.tree.map(
        np.asarray, rollout(reset(jax.random.PRNGKey(1), pools), jnp.array([False, False]), jnp.array([True, True])))
    assert np.all(collisions.max(0) >= 1)
    assert np.all(poses[:, :, 0] < 15.0 - 0.35 + 0.04)  # the wall holds the base (soft contact)
    assert np.all(poses[60, :, 0] > 15.0 - 0.35 - 0.05)  # after driving up to it
    for b in range(2):  # pushing the wall without moving ends the episode as stuck, collisions counted
        t = int(np.argmax(ended[:, b]))
        assert ended[t, b] and REASONS[finished["reason"][t, b]] == "stuck" and finished["collisions"][t, b] >= 1


def test_cli_render(tmp_path):
    main(["render", "--scene", "cluttered-easy:0", "--pose", "start", "--out", str(tmp_path)])
    m = mujoco.MjModel.from_xml_path(str(tmp_path / "scene.xml"))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    assert m.camera(0).name == "rgbd" and m.body(m.cam_bodyid[0]).name == "robot"
    f = np.load(tmp_path / "frame.npz")
    assert f["depth"].shape == (NAVDP_HEIGHT, NAVDP_SIZE) and f["depth"].dtype == np.float32
    assert f["rgb"].shape == (NAVDP_HEIGHT, NAVDP_SIZE, 3) and f["rgb"].dtype == np.uint8
    assert np.isinf(f["depth"]).any() and (f["depth"][np.isfinite(f["depth"])] > 0).all()  # no range rule
    np.testing.assert_allclose([f["fx"], f["fy"], f["cx"], f["cy"]], [166.81, 166.81, 112.0, 63.0], rtol=1e-6)
    np.testing.assert_allclose(f["cam_pos"], d.cam_xpos[0], atol=1e-5)
    np.testing.assert_allclose(f["cam_xmat"], d.cam_xmat[0].reshape(3, 3), atol=1e-5)
    assert (tmp_path / "frame.png").stat().st_size > 0


def test_config_refuses_mismatched_control_period():
    with pytest.raises(ValueError, match="mpc.dt"):
        PointGoalConfig(control_dt=0.05)
    with pytest.raises(ValueError, match="multiple of control_dt"):
        PointGoalConfig(tick=0.15)
    assert PointGoalConfig(tick=0.3).controls_per_tick == 3
    with pytest.raises(ValueError, match="multiple of robot.timestep"):
        PointGoalConfig(robot=dataclasses.replace(DINGO, timestep=0.03))


def test_spl_of_a_failure_is_zero_whatever_its_geodesic():
    from types import SimpleNamespace

    episode = SimpleNamespace(geodesic=jnp.array([jnp.nan, 4.0, jnp.nan]), goal=jnp.zeros((3, 2)))
    state = SimpleNamespace(success=jnp.array([False, True, True]), path_length=jnp.array([3.0, 5.0, 4.0]),
                            episode=episode, collisions=jnp.zeros(3, jnp.int32), steps=jnp.ones(3, jnp.int32),
                            pose=jnp.zeros((3, 3)))
    np.testing.assert_allclose(task_metrics(state, 0.1)["spl"], [0.0, 0.8, np.nan])
