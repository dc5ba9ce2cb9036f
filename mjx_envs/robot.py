"""The differential-drive base (Clearpath Dingo-like) and its MJX physics.

The base moves in the plane through three joints of one body: world-aligned slides ``x``,
``y`` and a hinge ``yaw`` (qpos = (x, y, yaw)). Three velocity actuators servo the joint
velocities to the world-frame image of the commanded body-frame (v, w): the servo on the
lateral direction keeps the base non-holonomic, contacts push back against the servos.

Collider: one horizontal capsule (radius = half the width, length = the base length),
because MJX's JAX backend collides capsules with boxes (``capsule_convex``) and
cylinders (``capsule_cylinder``), while box-cylinder has no collision function.

Batching different scenes: scenes of one family share padded sizes, so one MJCF (built
with ``mjcf.scene_xml(..., pad=True)``: every box / cylinder slot is a geom, padding slots
parked far below the floor) gives one ``mjx.Model`` structure. Per env only the obstacle
geoms' ``geom_pos``, ``geom_quat``, ``geom_size`` and ``geom_rbound`` differ;
``Physics.model_for(scene)`` writes them into the shared model, so a batch is a vmap over
scenes whose model has batched leaves only in those four fields. A broad phase
(``max_geom_pairs``) keeps the nearest obstacles per collision function, ranked by
bounding-sphere gap (long walls rank early; more than that many candidates around the
base at once would drop the farthest).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

from mjx_envs.scene.core import empty_scene


@dataclasses.dataclass(frozen=True)
class RobotSpec:
    """Geometry, camera and physics constants of the base."""

    length: float = 0.7  # m, capsule end to end
    width: float = 0.5  # m, capsule diameter
    collider_z: float = 0.25  # capsule axis height
    mass: float = 11.0  # kg
    cam_x: float = 0.3  # camera forward offset from the base centre
    cam_z: float = 0.3  # camera height above the floor
    cam_width: int = 640
    cam_height: int = 360
    cam_f: float = 476.6  # px, fx = fy
    timestep: float = 0.05  # physics step, s (implicitfast: the velocity servos are implicit)
    kv_lin: float = 300.0  # N s/m, velocity servo gain
    kv_yaw: float = 20.0  # N m s/rad
    force_lin: float = 150.0  # N, servo force limit
    torque_yaw: float = 30.0  # N m
    solver_iterations: int = 4
    max_geom_pairs: int = 12  # broad phase: nearest obstacles (by bounding sphere) per collision function

    @property
    def fovy_deg(self) -> float:
        return float(np.degrees(2.0 * np.arctan(0.5 * self.cam_height / self.cam_f)))


DINGO = RobotSpec()

# Camera orientation in the base frame, MuJoCo convention: columns are the camera's x
# (right = -y of the base), y (up = +z) and z (backwards = -x); it looks along base +x.
CAM_ROT = np.array([[0.0, 0.0, -1.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], np.float32)

PARK_Z = -1000.0  # padding obstacle slots sit this far below the floor


def yaw_quat(yaw):
    """MuJoCo quaternion (w, x, y, z) of a rotation by ``yaw`` about z."""
    h = 0.5 * jnp.asarray(yaw)
    z = jnp.zeros_like(h)
    return jnp.stack([jnp.cos(h), z, z, jnp.sin(h)], -1)


def obstacle_geoms(scene):
    """Per-slot (pos, quat, size, rbound) of the scene's boxes then cylinders; padding parked."""
    nb, nc, _ = scene.sizes
    box_size, cyl_size = jnp.asarray(scene.box_half), jnp.stack(
        [scene.cyl_radius, scene.cyl_half_height, jnp.zeros_like(scene.cyl_radius)], -1)
    pos = jnp.concatenate([scene.box_pos, scene.cyl_pos])
    quat = jnp.concatenate([yaw_quat(scene.box_yaw), yaw_quat(jnp.zeros(nc))])
    size = jnp.concatenate([box_size, cyl_size]).astype(jnp.float32)
    rbound = jnp.concatenate([jnp.linalg.norm(box_size, axis=-1), jnp.linalg.norm(cyl_size, axis=-1)])
    valid = jnp.concatenate([scene.box_valid, scene.cyl_valid])
    park = jnp.stack([jnp.zeros(nb + nc), jnp.zeros(nb + nc), jnp.full(nb + nc, PARK_Z)], -1)
    pos = jnp.where(valid[:, None], pos, park)
    size = jnp.where(valid[:, None], size, 0.01)
    rbound = jnp.where(valid, rbound, 0.02)
    return pos, quat, size, rbound


@dataclasses.dataclass(frozen=True)
class Physics:
    """MJX physics of the base, shared by every scene of one family (same padded sizes)."""

    model: mjx.Model  # every obstacle slot parked; a scene's obstacle geoms are placed per env
    spec: RobotSpec
    substeps: int  # physics steps per control period
    obstacle_adr: int  # geom id of box_0; boxes then cylinders are contiguous
    collider: int  # geom id of the robot's capsule

    @classmethod
    def build(cls, template, spec: RobotSpec = DINGO, period: float = 0.1) -> "Physics":
        """Compiles the model for scenes of ``template``'s padded sizes (any scene of the family):
        every obstacle slot parked, as `model_for` places a scene's obstacles per env, so that the
        model, and every program it is traced into, is the same for all scenes of those sizes;
        ``step`` then advances ``period`` seconds."""
        from mjx_envs.mjcf import scene_xml

        m = mujoco.MjModel.from_xml_string(scene_xml(empty_scene(*template.sizes), pad=True, mesh=False, spec=spec))
        gid = lambda name: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
        nb, nc, _ = template.sizes
        adr = gid("box_0") if nb else gid("cyl_0")
        names = [f"box_{i}" for i in range(nb)] + [f"cyl_{i}" for i in range(nc)]
        assert [gid(n) for n in names] == list(range(adr, adr + nb + nc)), "obstacle geoms not contiguous"
        substeps = round(period / spec.timestep)
        if substeps < 1 or abs(period / spec.timestep - substeps) > 1e-6:
            raise ValueError(f"control period {period} s is not a multiple of the physics timestep {spec.timestep} s")
        return cls(mjx.put_model(m, impl="jax"), spec, substeps, adr, gid("robot_collider"))

    def model_for(self, scene) -> mjx.Model:
        """The shared model with ``scene``'s obstacles (jit/vmap friendly)."""
        pos, quat, size, rbound = obstacle_geoms(scene)
        sl = slice(self.obstacle_adr, self.obstacle_adr + pos.shape[0])
        m = self.model
        return m.tree_replace({
            "geom_pos": m.geom_pos.at[sl].set(pos), "geom_quat": m.geom_quat.at[sl].set(quat),
            "geom_size": m.geom_size.at[sl].set(size), "geom_rbound": m.geom_rbound.at[sl].set(rbound)})

    def init(self, pose) -> mjx.Data:
        """Data at rest at ``pose`` = (x, y, yaw)."""
        return mjx.make_data(self.model).replace(qpos=jnp.asarray(pose, jnp.float32))

    def contacts(self, data: mjx.Data) -> jax.Array:
        """Number of penetrating robot-obstacle contact points."""
        c = data._impl.contact
        robot = (c.geom1 == self.collider) | (c.geom2 == self.collider)
        return jnp.sum(robot & (c.dist < 0)).astype(jnp.int32)

    def step(self, model: mjx.Model, data: mjx.Data, v, w) -> tuple[mjx.Data, jax.Array]:
        """One control period at body-frame command (v, w); returns data and the max contact count
        over the states the period reaches (each substep's result, the period's end included)."""
        def sub(d, _):
            yaw = d.qpos[2]
            d = mjx.step(model, d.replace(ctrl=jnp.stack([v * jnp.cos(yaw), v * jnp.sin(yaw), w])))
            return d, self.contacts(d)

        # mjx.step collides the state it starts from: substep i's count is the state substep i-1
        # reached, so the period's first count belongs to the last period and its end is collided here
        data, n = jax.lax.scan(sub, data, None, length=self.substeps)
        end = self.contacts(mjx.collision(model, mjx.kinematics(model, data)))
        return data, jnp.maximum(n[1:].max(initial=0), end)


def body_velocity(data: mjx.Data) -> jax.Array:
    """(v forward, v lateral, w) of the base in its own frame."""
    c, s = jnp.cos(data.qpos[2]), jnp.sin(data.qpos[2])
    vx, vy, w = data.qvel[0], data.qvel[1], data.qvel[2]
    return jnp.stack([c * vx + s * vy, -s * vx + c * vy, w])


def camera_pose(pose, spec: RobotSpec = DINGO) -> tuple[jax.Array, jax.Array]:
    """World ``cam_pos`` (3,) and ``cam_xmat`` (3, 3) (MuJoCo camera convention) at base ``pose``."""
    x, y, yaw = pose[0], pose[1], pose[2]
    c, s, zero, one = jnp.cos(yaw), jnp.sin(yaw), jnp.zeros_like(yaw), jnp.ones_like(yaw)
    rot = jnp.stack([jnp.stack([c, -s, zero]), jnp.stack([s, c, zero]), jnp.stack([zero, zero, one])])
    pos = jnp.stack([x + c * spec.cam_x, y + s * spec.cam_x, jnp.full_like(x, spec.cam_z)])
    return pos, rot @ jnp.asarray(CAM_ROT)
