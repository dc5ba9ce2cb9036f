"""MJCF export, MJX physics of the base and the tracking MPC."""
import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from mjx_envs import mpc
from mjx_envs.mjcf import scene_xml
from mjx_envs.robot import DINGO, Physics, camera_pose
from mjx_envs.scene.core import empty_scene


def small_scene():
    s = empty_scene(3, 2, 2)
    s.box_pos[:2] = [[3.0, 0.0, 0.5], [0.0, -3.0, 0.5]]
    s.box_yaw[:2] = [0.3, 0.0]
    s.box_valid[:2] = True
    s.box_visible[1] = False
    s.cyl_pos[0] = [0.0, 3.0, 0.5]
    s.cyl_valid[0] = True
    s.tri[0] = [[-4, -1, 0], [-4, 1, 0], [-4, 0, 2]]
    s.tri_valid[0] = True
    return s


def test_mjcf_geoms_and_camera():
    pose = (1.0, -0.5, 0.8)
    m = mujoco.MjModel.from_xml_string(scene_xml(small_scene(), pose))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    names = [m.geom(i).name for i in range(m.ngeom)]
    assert {"floor", "box_0", "box_1", "cyl_0", "tri_mesh"} <= set(names) and "box_2" not in names
    assert m.geom("box_1").rgba[3] == 0 and m.geom("box_1").contype[0] == 1
    assert m.geom("tri_mesh").contype[0] == 0 and m.geom("tri_mesh").conaffinity[0] == 0
    assert m.camera(0).name == "rgbd" and m.body(m.cam_bodyid[0]).name == "robot"
    assert np.isclose(m.cam_fovy[0], np.degrees(2 * np.arctan(180 / 476.6)))
    pos, xmat = camera_pose(jnp.asarray(pose))
    np.testing.assert_allclose(d.cam_xpos[0], pos, atol=1e-6)
    np.testing.assert_allclose(d.cam_xmat[0].reshape(3, 3), xmat, atol=1e-6)
    np.testing.assert_allclose(-xmat[:, 2], [np.cos(0.8), np.sin(0.8), 0.0], atol=1e-6)  # looks forward
    np.testing.assert_allclose(d.cam_xpos[0][2], DINGO.cam_z)
    d.qpos[:] = [0.5, 0.2, 0.1]  # qpos moves the base in world axes
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(d.xpos[m.body("robot").id][:2], [1.5, -0.3], atol=1e-6)


def test_mjcf_geometry_exact():
    s = small_scene()
    m = mujoco.MjModel.from_xml_string(scene_xml(s, robot=False))
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    g = m.geom("box_0")
    np.testing.assert_allclose(g.size, s.box_half[0])
    np.testing.assert_allclose(d.geom_xpos[g.id], s.box_pos[0], atol=1e-6)
    c, sn = np.cos(0.3), np.sin(0.3)
    np.testing.assert_allclose(d.geom_xmat[g.id].reshape(3, 3)[:2, :2], [[c, -sn], [sn, c]], atol=1e-6)
    gid = np.zeros(1, np.int32)
    t = mujoco.mj_ray(m, d, np.array([0.0, 0.0, 1.0]), np.array([-1.0, 0.0, 0.0]), None, 1, -1, gid)
    assert np.isclose(t, 4.0, atol=1e-6) and m.geom(gid[0]).name == "tri_mesh"


def drive(physics, scenes, poses, cmds, ticks):
    def one(scene, pose, cmd):
        model = physics.model_for(scene)

        def f(d, _):
            d, n = physics.step(model, d, cmd[0], cmd[1])
            return d, (d.qpos, n)

        return jax.lax.scan(f, physics.init(pose), None, length=ticks)[1]

    return jax.jit(jax.vmap(one))(scenes, poses, cmds)


def test_physics_batch_of_scenes_and_contacts():
    """Env 0 drives into a yawed box, env 1 (box moved away) drives free, env 2 into a
    cylinder, env 3 turns on the spot: one model, per-env obstacle geoms."""
    a, b = small_scene(), small_scene()
    b.box_pos[0] = [8.0, 0.0, 0.5]
    scenes = jax.tree.map(lambda *x: jnp.stack(x), a, b, a, a)
    poses = jnp.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, np.pi / 2], [0.0, 0.0, 0.0]])
    cmds = jnp.array([[0.5, 0.0], [0.5, 0.0], [0.5, 0.0], [0.0, 0.4]])
    qpos, contacts = drive(Physics.build(a), scenes, poses, cmds, 60)
    assert np.all(np.isfinite(qpos))
    face = 3.0 - 0.5 / np.cos(0.3)  # the yawed box's face crosses y = 0 here
    front = float(qpos[0, -1, 0]) + 0.35  # capsule front
    assert face - 0.1 < front < face + 0.02  # stopped at the box, not through it
    assert int(contacts[0].max()) > 0 and int(contacts[0, :5].max()) == 0
    np.testing.assert_allclose(qpos[1, -1, 0], 0.5 * 6.0, atol=0.1)  # 6 s at 0.5 m/s, free
    assert int(contacts[1].max()) == 0
    assert np.abs(np.asarray(qpos[1, -1, 1:])).max() < 1e-3  # no lateral drift
    assert 2.5 - 0.35 - 0.1 < float(qpos[2, -1, 1]) < 2.5 - 0.35 + 0.02 and int(contacts[2].max()) > 0
    np.testing.assert_allclose(qpos[3, 19, 2], 0.4 * 2.0, atol=0.05)
    np.testing.assert_allclose(qpos[3, -1, :2], 0.0, atol=1e-3)


def arc(radius=2.0, angle=1.5):
    phi = np.linspace(0, angle, 25)[1:]
    return np.stack([radius * np.sin(phi), radius * (1 - np.cos(phi)), np.zeros(24)], -1).astype(np.float32)


@functools.partial(jax.jit, static_argnums=2)
def track(traj, x0, ticks, cfg=mpc.MPCConfig()):
    """Closed loop on the exact unicycle: one MPC solve per 0.1 s, held over 10 sub-steps."""
    path = mpc.trajectory_to_path(traj[:, :2], jnp.zeros(3))

    def f(c, _):
        x, u = c
        u = mpc.control(cfg, path, x, u)
        x = mpc.rollout(x, jnp.tile(u[:1], (10, 1)), cfg.dt / 10)[-1]
        return (x, u), (x, u[0])

    return jax.lax.scan(f, (x0, jnp.zeros((cfg.horizon, 2))), None, length=ticks)[1]


def test_mpc_tracks_arc():
    """A 2 m radius arc: cross-track error stays below 2 cm, the base stops at its end."""
    x, u = map(np.asarray, track(arc(), jnp.zeros(3), 80))
    err = np.abs(np.linalg.norm(x[:, :2] - [0.0, 2.0], axis=1) - 2.0)
    assert err.max() < 0.02
    np.testing.assert_allclose(x[-1, :2], arc()[-1, :2], atol=0.05)
    assert u[:, 0].min() >= 0 and u[:, 0].max() <= 0.5 + 1e-6 and np.abs(u[:, 1]).max() <= 0.5 + 1e-6
    assert u[10:30, 0].mean() > 0.45  # cruises near v_max


def test_unrolled_mpc_solves_the_same():
    cfg = mpc.MPCConfig()
    path = mpc.trajectory_to_path(jnp.asarray(arc()[:, :2]), jnp.zeros(3))
    pose, u0 = jnp.array([0.1, -0.05, 0.2]), jnp.zeros((cfg.horizon, 2))
    rolled = mpc.control(cfg, path, pose, u0)
    unrolled = mpc.control(dataclasses.replace(cfg, unroll=True), path, pose, u0)
    np.testing.assert_allclose(unrolled, rolled, atol=1e-5)


@pytest.mark.parametrize("angle", [150.0, 180.0, -135.0])
def test_mpc_turns_round_to_a_path_behind(angle):
    """A path pointing behind the base: it turns on the spot, then drives along it."""
    a = np.radians(angle)
    traj = np.zeros((24, 3), np.float32)
    traj[:, :2] = np.linspace(0, 2, 25)[1:, None] * [np.cos(a), np.sin(a)]
    x = np.asarray(track(traj, jnp.zeros(3), 140)[0])
    assert np.abs(x[20, :2]).max() < 0.05  # turning on the spot
    np.testing.assert_allclose(x[-1, :2], traj[-1, :2], atol=0.15)


def test_mpc_turns_toward_side_point():
    """NavDP's stop rule (a point 1 m to the side) turns the base on the spot first."""
    traj = np.zeros((24, 3), np.float32)
    traj[:, 1] = np.linspace(0, 1, 25)[1:]
    x = np.asarray(track(traj, jnp.zeros(3), 80)[0])
    assert np.abs(x[9, :2]).max() < 0.05 and x[9, 2] > 0.4
    np.testing.assert_allclose(x[-1, :2], [0.0, 1.0], atol=0.1)


def test_contacts_are_counted_in_the_period_that_reaches_them():
    """A period's count covers the states it reaches, its end included (CPU MuJoCo collides
    each period's end state as the reference), not the state it starts from."""
    scene = small_scene()
    physics = Physics.build(scene)
    qpos, contacts = drive(physics, jax.tree.map(lambda x: jnp.asarray(x)[None], scene),
                           jnp.zeros((1, 3)), jnp.array([[0.5, 0.0]]), 60)
    m = mujoco.MjModel.from_xml_string(scene_xml(scene, pad=True, mesh=False))
    d = mujoco.MjData(m)
    robot = m.geom("robot_collider").id

    def penetrating(q):
        d.qpos[:] = q
        mujoco.mj_forward(m, d)
        c = d.contact[:d.ncon]
        return int(np.sum(((c.geom1 == robot) | (c.geom2 == robot)) & (c.dist < 0)))

    end = np.array([penetrating(q) for q in np.asarray(qpos[0], np.float64)])
    n = np.asarray(contacts[0])
    assert end.any() and np.all(n[end > 0] > 0)
    assert int(np.argmax(n > 0)) == int(np.argmax(end > 0))
