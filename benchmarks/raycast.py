"""Ray-caster throughput: the JAX RGB-D camera against MuJoCo's own ray casts on the same scenes.

    python -m benchmarks.raycast [--quick] [--no-write] [--batches 16 64 256 1024] [--prims 16 64 256]

Scenes: a walled arena (4 boxes) plus boxes with yaw and upright cylinders (half each) up to
P primitives, different per env; cameras at random poses 0.3 m above the floor. Rows:
``jax`` (``render`` vmapped over B envs at WxH, depth + shaded RGB), ``mujoco`` (CPU
``mj_multiRay`` over the same frames' rays of the first 16 envs, one frame after another on
one thread, depth only: a one-core baseline, not a same-device ratio on a GPU) and, where JAX
runs on a GPU, ``mjx`` (``mjx.ray`` vmapped over rays and frames; it has no cylinder
intersection, so cylinders are missed). Appends a section with the device to
benchmarks/RESULTS.md unless ``--no-write`` (``--quick`` never writes).
"""
from __future__ import annotations

import argparse
import datetime
import pathlib
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mjx_envs import camera, mjcf
from mjx_envs.scene.core import Parts, stack_scenes

RESULTS = pathlib.Path(__file__).with_name("RESULTS.md")


def scene(prims: int, seed: int, half: float = 15.0):
    """Arena walls plus ``prims - 4`` boxes and cylinders, padded to ``prims`` of each kind."""
    rng = np.random.default_rng(seed)
    p = Parts()
    for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
        p.box((sx * (half + 0.1), sy * (half + 0.1), 0.75), (0.1, half + 0.2, 0.75) if sx else (half + 0.2, 0.1, 0.75))
    for k in range(max(prims - 4, 0)):
        hz = rng.uniform(0.2, 1.0)
        xy = rng.uniform(-half, half, 2)
        if k % 2:
            p.cylinder((*xy, hz), rng.uniform(0.1, 0.6), hz, rng.random(3))
        else:
            p.box((*xy, hz), (*rng.uniform(0.15, 0.8, 2), hz), rng.uniform(-np.pi, np.pi), rng.random(3))
    return p.scene((-half, half, -half, half), (prims, prims, 0))


def poses(n: int, seed: int = 0, half: float = 14.0):
    rng = np.random.default_rng(seed)
    yaw = rng.uniform(-np.pi, np.pi, n)
    pos = np.stack([*rng.uniform(-half, half, (2, n)), np.full(n, 0.3)], -1)
    c, s, z, o = np.cos(yaw), np.sin(yaw), np.zeros(n), np.ones(n)
    xmat = np.stack([np.stack([s, -c, z], -1), np.stack([z, z, o], -1), np.stack([-c, -s, z], -1)], -1)
    return pos.astype(np.float32), xmat.astype(np.float32)


def _time(fn, repeats: int) -> float:
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def _rays(xmat, w, h, cfg):
    fx, fy, cx, cy = camera.intrinsics(cfg, w, h)
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    d = np.stack([(u + 0.5 - cx) / fx, -(v + 0.5 - cy) / fy, -np.ones(u.shape)], -1).reshape(-1, 3)
    return d @ np.asarray(xmat, np.float64).T


def bench_jax(scenes, pos, xmat, size, repeats, cfg):
    w, h = size
    batch = jax.tree.map(jnp.asarray, scenes)
    f = jax.jit(jax.vmap(lambda s, p, m: camera.render(s, p, m, cfg, w, h)))
    return _time(lambda: f(batch, pos, xmat), repeats)


def _model(s):
    m = mujoco.MjModel.from_xml_string(mjcf.scene_xml(s, robot=False))
    return m, mujoco.MjData(m)


def bench_mujoco(scenes, pos, xmat, size, repeats, cfg):
    """Seconds to cast one frame per (scene, pose), one after another on one thread."""
    frames = []
    for s, p, x in zip(scenes, pos, xmat):
        m, d = _model(s)
        mujoco.mj_forward(m, d)
        frames.append((m, d, np.asarray(p, np.float64), _rays(x, *size, cfg).ravel()))
    n = len(frames[0][3]) // 3
    gid, dist = np.zeros(n, np.int32), np.zeros(n)

    def cast():
        for m, d, p, vec in frames:
            mujoco.mj_multiRay(m, d, p, vec, None, 1, -1, gid, dist, None, n, np.inf)
    return _time(cast, repeats)


def bench_mjx(s, pos, xmat, size, repeats, cfg):
    from mujoco import mjx

    m, d = _model(s)
    mujoco.mj_forward(m, d)  # geom poses on the CPU: mjx.forward cannot scan a model without DoFs
    mm, dd = mjx.put_model(m), mjx.put_data(m, d)
    vec = jnp.asarray(np.stack([_rays(x, *size, cfg) for x in xmat]), jnp.float32)  # (B, R, 3)
    per_ray = jax.vmap(lambda p, v: mjx.ray(mm, dd, p, v)[0], in_axes=(None, 0))
    f = jax.jit(jax.vmap(per_ray))
    return _time(lambda: f(jnp.asarray(pos), vec), repeats)


def run(batches=(16, 64, 256, 1024), prims=(16, 64, 256), size=(224, 224), repeats=5, mjx_baseline=None,
        mjx_max_batch: int = 64, mujoco_frames: int = 16) -> list[dict]:
    """One row per (method, primitives, batch) with seconds per call, rays/s and frames/s."""
    cfg = camera.CameraConfig()
    gpu = jax.default_backend() == "gpu"
    mjx_baseline = gpu if mjx_baseline is None else mjx_baseline
    rays = size[0] * size[1]
    rows = []
    for p in prims:
        scenes = [scene(p, seed) for seed in range(max(batches))]
        pos, xmat = poses(max(batches))
        row = lambda method, b, t: rows.append({"method": method, "prims": p, "batch": b, "seconds": t,
                                                "rays_per_s": b * rays / t, "frames_per_s": b / t})
        n = min(mujoco_frames, max(batches))  # the same scenes and poses as the first n JAX envs
        row("mujoco", n, bench_mujoco(scenes[:n], pos[:n], xmat[:n], size, repeats, cfg))
        for b in batches:
            row("jax", b, bench_jax(stack_scenes(scenes[:b]), pos[:b], xmat[:b], size, repeats, cfg))
            if mjx_baseline and b <= mjx_max_batch:
                row("mjx", b, bench_mjx(scenes[0], pos[:b], xmat[:b], size, repeats, cfg))
    return rows


def table(rows) -> str:
    lines = ["| method | primitives | batch | ms / call | rays/s | RGB-D frames/s |", "|---|---:|---:|---:|---:|---:|"]
    lines += [f"| {r['method']} | {r['prims']} | {r['batch']} | {r['seconds'] * 1e3:.2f} | {r['rays_per_s']:.3g} | "
              f"{r['frames_per_s']:.1f} |" for r in rows]
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="batch 16, 16 and 64 primitives, 2 repeats; no write")
    ap.add_argument("--batches", type=int, nargs="+", default=[16, 64, 256, 1024])
    ap.add_argument("--prims", type=int, nargs="+", default=[16, 64, 256])
    ap.add_argument("--size", type=int, nargs=2, default=[224, 224], metavar=("W", "H"))
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-mjx", action="store_true", help="skip the MJX baseline")
    ap.add_argument("--no-write", action="store_true", help=f"do not append to {RESULTS}")
    args = ap.parse_args(argv)
    batches, prims, repeats = ((16,), (16, 64), 2) if args.quick else (args.batches, args.prims, args.repeats)
    dev = jax.devices()[0]
    head = (f"device: {dev.platform} {dev.device_kind}, jax {jax.__version__}, mujoco {mujoco.__version__}, "
            f"{args.size[0]}x{args.size[1]} px")
    print(head, flush=True)
    rows = run(batches, prims, tuple(args.size), repeats, False if args.no_mjx else None)
    text = table(rows)
    print(text)
    if not (args.quick or args.no_write):
        with RESULTS.open("a") as f:
            f.write(f"\n## Ray caster ({datetime.date.today()}): {dev.device_kind}\n\n"
                    f"`python -m benchmarks.raycast` — {head}. mujoco: CPU mj_multiRay, the first "
                    f"envs' frames on one thread, depth only; mjx: mjx.ray (no cylinders).\n\n{text}\n")


if __name__ == "__main__":
    main()
