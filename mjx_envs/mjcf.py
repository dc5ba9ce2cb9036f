"""MJCF export of a scene and the robot.

Geoms carry the scene's exact geometry: ``box_{i}`` and ``cyl_{i}`` (i = slot index in
the Scene arrays; collision-only boxes have rgba alpha 0), ``tri_mesh`` (all valid
triangles as one visual-only mesh), the floor plane ``floor`` (visual only: the base is
planar). The robot body ``robot`` holds the model's first (and only) camera ``rgbd``.
"""
from __future__ import annotations

import numpy as np

from mjx_envs.robot import CAM_ROT, DINGO, RobotSpec, obstacle_geoms

_OBSTACLE = 'contype="1" conaffinity="1"'
_VISUAL = 'contype="0" conaffinity="0"'


def _f(a) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.ravel(a))


def _rgba(rgb, alpha: float) -> str:
    return _f(np.append(np.asarray(rgb, np.float64), alpha))


def _obstacles(scene, pad: bool) -> list[str]:
    pos, quat, size, _ = (np.asarray(a) for a in obstacle_geoms(scene))
    nb = scene.sizes[0]
    lines = []
    for i in range(len(pos)):
        is_box = i < nb
        j = i if is_box else i - nb
        valid = bool(np.asarray(scene.box_valid if is_box else scene.cyl_valid)[j])
        if not (valid or pad):
            continue
        visible = (not is_box or bool(np.asarray(scene.box_visible)[j])) and valid
        rgb = np.asarray(scene.box_rgb if is_box else scene.cyl_rgb)[j]
        kind, sz = ("box", size[i]) if is_box else ("cylinder", size[i][:2])
        lines.append(
            f'<geom name="{"box" if is_box else "cyl"}_{j}" type="{kind}" pos="{_f(pos[i])}" '
            f'quat="{_f(quat[i])}" size="{_f(sz)}" rgba="{_rgba(rgb, 1.0 if visible else 0.0)}" {_OBSTACLE}/>')
    return lines


def _mesh(scene) -> tuple[list[str], list[str]]:
    valid = np.asarray(scene.tri_valid, bool)
    if not valid.any():
        return [], []
    tri = np.asarray(scene.tri, np.float64)[valid]
    tri = np.concatenate([tri, tri]) if len(tri) == 1 else tri  # MuJoCo wants >= 4 vertices
    rgb = np.asarray(scene.tri_rgb, np.float64)[valid].mean(0)
    asset = [f'<mesh name="tri_mesh" inertia="shell" vertex="{_f(tri)}" '
             f'face="{" ".join(map(str, range(3 * len(tri))))}"/>']
    geom = [f'<geom name="tri_mesh" type="mesh" mesh="tri_mesh" rgba="{_rgba(rgb, 1.0)}" {_VISUAL}/>']
    return asset, geom


def robot_xml(pose, spec: RobotSpec = DINGO) -> list[str]:
    """The base body at ``pose`` = (x, y, yaw) for qpos = 0; joints slide in world axes."""
    x, y, yaw = map(float, pose)
    c, s = np.cos(yaw), np.sin(yaw)
    half = 0.5 * (spec.length - spec.width)
    r, z = 0.5 * spec.width, spec.collider_z
    izz = spec.mass * (spec.length ** 2 + spec.width ** 2) / 12.0
    cam_axes = _f(CAM_ROT[:, :2].T)
    return [
        f'<body name="robot" pos="{_f([x, y, 0.0])}" quat="{_f([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)])}">',
        f'  <camera name="rgbd" pos="{_f([spec.cam_x, 0.0, spec.cam_z])}" xyaxes="{cam_axes}" '
        f'fovy="{spec.fovy_deg:.9g}"/>',
        f'  <joint name="x" type="slide" axis="{_f([c, -s, 0])}"/>',
        f'  <joint name="y" type="slide" axis="{_f([s, c, 0])}"/>',
        '  <joint name="yaw" type="hinge" axis="0 0 1"/>',
        f'  <inertial pos="0 0 {z:.9g}" mass="{spec.mass:.9g}" diaginertia="{_f([izz / 2, izz / 2, izz])}"/>',
        f'  <geom name="robot_collider" type="capsule" fromto="{_f([-half, 0, z, half, 0, z])}" size="{r:.9g}" '
        'rgba="0.2 0.2 0.2 0" group="3" contype="1" conaffinity="1"/>',
        f'  <geom name="robot_chassis" type="box" pos="0 0 0.15" size="{_f([spec.length / 2 - 0.05, r - 0.03, 0.1])}" '
        f'rgba="0.85 0.75 0.1 1" group="1" {_VISUAL}/>',
        '</body>',
    ]


def _actuators(spec: RobotSpec) -> list[str]:
    lin = f'kv="{spec.kv_lin:.9g}" forcelimited="true" forcerange="{-spec.force_lin:.9g} {spec.force_lin:.9g}"'
    ang = f'kv="{spec.kv_yaw:.9g}" forcelimited="true" forcerange="{-spec.torque_yaw:.9g} {spec.torque_yaw:.9g}"'
    return ["<actuator>", f'  <velocity name="vx" joint="x" {lin}/>', f'  <velocity name="vy" joint="y" {lin}/>',
            f'  <velocity name="wz" joint="yaw" {ang}/>', "</actuator>"]


def scene_xml(scene, pose=(0.0, 0.0, 0.0), robot: bool = True, *, pad: bool = False, mesh: bool = True,
              spec: RobotSpec = DINGO) -> str:
    """MJCF of ``scene`` (numpy leaves, unbatched) with the robot at ``pose`` = (x, y, yaw).

    ``pad`` writes every box / cylinder slot (padding parked below the floor) so that all
    scenes of a family give the same model structure; ``mesh=False`` drops the visual mesh.
    """
    fl = np.asarray(scene.floor_rgb, np.float64)
    assets, mesh_geom = _mesh(scene) if mesh else ([], [])
    body = [
        '<mujoco model="jaxnav_scene">',
        '<compiler angle="radian"/>',
        f'<option timestep="{spec.timestep:.9g}" integrator="implicitfast" '
        f'iterations="{spec.solver_iterations}" ls_iterations="{spec.solver_iterations}"/>',
        f'<custom><numeric name="max_geom_pairs" data="{spec.max_geom_pairs}"/></custom>',
        '<visual><global offwidth="1280" offheight="720"/></visual>',
        '<asset>',
        f'<texture name="floor_tex" type="2d" builtin="checker" width="64" height="64" '
        f'rgb1="{_f(fl[0])}" rgb2="{_f(fl[1])}"/>',
        '<material name="floor_mat" texture="floor_tex" texrepeat="1 1" texuniform="true"/>',
        *assets,
        '</asset>',
        '<worldbody>',
        '<light name="sun" pos="0 0 20" dir="0 0 -1" directional="true"/>',
        f'<geom name="floor" type="plane" size="0 0 0.1" material="floor_mat" {_VISUAL}/>',
        *_obstacles(scene, pad),
        *mesh_geom,
        *(robot_xml(pose, spec) if robot else []),
        '</worldbody>',
        *(_actuators(spec) if robot else []),
        '</mujoco>',
    ]
    return "\n".join(body) + "\n"


def write_scene_xml(path, scene, pose=(0.0, 0.0, 0.0), robot: bool = True, **kw) -> str:
    """Writes ``scene_xml(...)`` to ``path`` and returns the path."""
    with open(path, "w") as f:
        f.write(scene_xml(scene, pose, robot, **kw))
    return str(path)
