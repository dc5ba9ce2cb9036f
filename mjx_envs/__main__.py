"""Command line: render a scene's camera view, or run an episode with the expert.

    python -m mjx_envs render --scene SPEC --pose X,Y,YAW|start --out DIR [--size WxH]
    python -m mjx_envs episode --scene SPEC --policy expert --out DIR [--episode I]

SPEC is ``FAMILY:SEED``, ``usd:PATH`` or ``mesh:PATH``. ``render`` writes ``scene.xml``
(MJCF of scene + robot at the pose; its first camera ``rgbd`` is in the robot's body
tree), ``frame.npz`` (the camera's own image: ``depth`` (H, W) float32 z-depth, inf where
nothing is hit, no NavDP range rule; ``rgb`` (H, W, 3) uint8; ``fx, fy, cx, cy``;
``cam_pos`` (3,), ``cam_xmat`` (3, 3), MuJoCo camera convention) and ``frame.png``.
``episode`` writes ``topdown.png``, ``camera.gif`` and ``metrics.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from mjx_envs import camera, expert, viz
from mjx_envs.mjcf import write_scene_xml
from mjx_envs.robot import camera_pose
from mjx_envs.scene.families import make_scene
from mjx_envs.scene.grid import occupancy
from mjx_envs.task import REASONS, PointGoal, PointGoalConfig, metrics


def _pose(text: str, pool) -> np.ndarray:
    if text == "start":
        return np.asarray(pool.start[0], np.float64)
    pose = np.array([float(v) for v in text.split(",")])
    if pose.shape != (3,):
        raise SystemExit(f"error: --pose wants X,Y,YAW or 'start', got {text!r}")
    return pose


def _size(text: str) -> tuple[int, int]:
    w, h = (int(v) for v in text.lower().split("x"))
    return w, h


def render_cmd(args) -> None:
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scene, pool = make_scene(args.scene)
    pose = _pose(args.pose, pool)
    write_scene_xml(out / "scene.xml", scene, pose)
    cfg = camera.CameraConfig()
    width, height = args.size
    cam_pos, cam_xmat = camera_pose(jnp.asarray(pose, jnp.float32))
    depth, rgb = camera.render(scene, cam_pos, cam_xmat, cfg, width, height)
    fx, fy, cx, cy = camera.intrinsics(cfg, width, height)
    rgb8 = viz.to_uint8(rgb)
    np.savez(out / "frame.npz", depth=np.asarray(depth, np.float32), rgb=rgb8, fx=fx, fy=fy, cx=cx, cy=cy,
             cam_pos=np.asarray(cam_pos, np.float64), cam_xmat=np.asarray(cam_xmat, np.float64))
    viz.frame_png(out / "frame.png", rgb8, np.asarray(depth))
    print(f"wrote {out}/scene.xml, frame.npz, frame.png ({width}x{height})")


def episode_cmd(args) -> None:
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    scene, pool = make_scene(args.scene)
    ep = jax.tree.map(lambda x: x[args.episode], pool)
    env = PointGoal(scene, PointGoalConfig(max_time=args.max_time))
    plan = expert.plan_grid(occupancy(scene), ep.goal)
    reset, step = jax.jit(env.reset), jax.jit(env.step)
    act = jax.jit(expert.act)
    state = reset(jax.random.PRNGKey(args.seed), scene, ep)
    top = (camera.NAVDP_SIZE - camera.NAVDP_HEIGHT) // 2
    poses, frames = [np.asarray(state.pose)], [np.asarray(state.obs.frames[-1, top:top + camera.NAVDP_HEIGHT])]
    for _ in tqdm(range(round(args.max_time / env.cfg.tick)), desc="episode", unit="tick"):
        if bool(state.done):
            break
        state = step(state, act(plan, state.pose))
        poses.append(np.asarray(state.pose))
        frames.append(np.asarray(state.obs.frames[-1, top:top + camera.NAVDP_HEIGHT]))
    m = {k: float(v) for k, v in metrics(state, env.cfg.tick).items()}
    m.update(reason=REASONS[int(state.reason)], geodesic=float(ep.geodesic), scene=args.scene, episode=args.episode)
    path = np.stack(poses)
    viz.top_down(out / "topdown.png", scene, path[:, :2], np.asarray(ep.start), np.asarray(ep.goal),
                 env.cfg.success_dist, title=f"{args.scene} #{args.episode}: {m['reason']}, SPL {m['spl']:.2f}")
    viz.gif(out / "camera.gif", frames[::args.gif_every])
    (out / "metrics.json").write_text(json.dumps(m, indent=2))
    print(json.dumps(m))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m mjx_envs", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("render", help="MJCF + camera frame at a pose")
    r.add_argument("--scene", required=True)
    r.add_argument("--pose", default="start")
    r.add_argument("--out", required=True)
    r.add_argument("--size", type=_size, default=(camera.NAVDP_SIZE, camera.NAVDP_HEIGHT), help="WxH")
    e = sub.add_parser("episode", help="run one episode, write pictures and metrics")
    e.add_argument("--scene", required=True)
    e.add_argument("--policy", choices=["expert"], default="expert")
    e.add_argument("--out", required=True)
    e.add_argument("--episode", type=int, default=0)
    e.add_argument("--max-time", type=float, default=120.0)
    e.add_argument("--gif-every", type=int, default=2, help="keep every n-th camera frame")
    e.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    try:
        (render_cmd if args.cmd == "render" else episode_cmd)(args)
    except (OSError, ValueError) as e:  # an unreadable or bad scene, an unwritable --out: one line, status 1
        if os.environ.get("JAXNAV_TRACEBACK", "") not in ("", "0"):
            raise
        raise SystemExit(f"error: {' '.join(str(e).split()) or type(e).__name__} (JAXNAV_TRACEBACK=1 shows where)") from None


if __name__ == "__main__":
    main()
