"""Env policy-steps/s: MJX physics + MPC + NavDP RGB-D camera, batches of per-env scenes.

    python -m benchmarks.env_step [--quick] [--family cluttered-easy] [--batches 16 64 256] [--camera-traces tiles dense]

Each batch holds different scenes of one family (seeds 0..B-1), every env at its first
episode's start, driving a fixed forward trajectory (the policy is not timed). Reported:
full ticks (``VmapWrapper(AutoResetWrapper(PointGoal))``), and the parts alone: physics +
MPC (``advance``), camera (``observe``), and within ``advance`` the MPC solves and the MJX
physics steps of one tick each alone. With several ``--camera-traces`` each batch runs every
camera trace (``CameraConfig.trace``) in the same process: the full tick's ratio against the first,
and whether its first depth images equal the first trace's. ``open loops``: the compiled tick's
while loops without a known trip count (`open_loops`).
"""
from __future__ import annotations

import argparse
import re
import time

import jax
import jax.numpy as jnp
import numpy as np

from mjx_envs import camera, mpc
from mjx_envs.scene.core import stack_scenes
from mjx_envs.scene.episodes import stack_episodes
from mjx_envs.scene.families import make_scene
from mjx_envs.task import PointGoal, PointGoalConfig
from mjx_envs.wrappers import AutoResetWrapper, VmapWrapper

AHEAD = jnp.stack([jnp.linspace(0.2, 4.8, 24), jnp.zeros(24), jnp.zeros(24)], -1)


def _batch(family: str, n: int):
    """Scenes of seeds 0..n-1, each with a pool of its first 4 episodes."""
    scenes, pools = zip(*(make_scene(f"{family}:{seed}", n_episodes=4) for seed in range(n)))
    return stack_scenes(scenes), stack_episodes(list(pools))


_WHILE = re.compile(r"\s*(?:ROOT\s+)?%?[\w.-]+ = .*?\swhile\(")  # an HLO while instruction


def open_loops(hlo_text: str) -> int:
    """While instructions of a compiled program's HLO text without a known trip count (instructions,
    not executions: one in a loop body counts once). On a GPU each trip of such a loop copies its
    condition to the host (a sync), where a known count runs the body that many times; conditionals,
    which also read back, are not counted (the env step has none)."""
    return sum(1 for line in hlo_text.splitlines() if _WHILE.match(line)
               and "known_trip_count" not in line.partition("backend_config=")[2])


def _rates(fn, state, ticks: int, windows: int) -> list[float]:
    """Ticks/s of ``state = fn(state)`` in each of ``windows`` windows of ``ticks``, after one warm-up call."""
    state = jax.block_until_ready(fn(state))
    out = []
    for _ in range(windows):
        start = time.perf_counter()
        for _ in range(ticks):
            state = fn(state)
        jax.block_until_ready(state)
        out.append(ticks / (time.perf_counter() - start))
    return out


def bench(family: str, batch: int, ticks: int, mpc_unroll: bool = False, windows: int = 3,
          camera_trace: str = "tiles") -> dict:
    """Median ticks/s of the full tick and of each part over ``windows`` windows; ``full_range`` the
    full tick's lowest and highest window; ``open_loops`` those of the compiled full tick; ``depth``
    the first tick's depth images."""
    scenes, pools = _batch(family, batch)
    cfg = PointGoalConfig(mpc=mpc.MPCConfig(unroll=mpc_unroll), camera=camera.CameraConfig(trace=camera_trace))
    env = PointGoal(jax.tree.map(lambda x: np.asarray(x[0]), scenes), cfg)
    venv = VmapWrapper(AutoResetWrapper(env))
    states = jax.jit(venv.reset)(jax.random.split(jax.random.PRNGKey(0), batch), scenes, pools)
    traj = jnp.broadcast_to(AHEAD, (batch, *AHEAD.shape))
    advance = jax.jit(lambda s: jax.vmap(env.advance)(s, traj))
    observe = jax.jit(jax.vmap(env.observe))
    n = env.cfg.controls_per_tick
    paths = jax.vmap(mpc.trajectory_to_path)(traj[..., :2], states.env.pose)
    solve = jax.vmap(lambda path, pose, u: mpc.control(env.cfg.mpc, path, pose, u))
    control_only = jax.jit(lambda u: jax.lax.fori_loop(0, n, lambda _, u: solve(paths, states.env.pose, u), u))
    physics_only = jax.jit(jax.vmap(lambda scene, d: jax.lax.fori_loop(
        0, n, lambda _, d: env.physics.step(env.physics.model_for(scene), d, 0.3, 0.1)[0], d)))
    t0 = time.perf_counter()
    full = jax.jit(lambda s: venv.step(s, traj)).lower(states).compile()
    depth = np.asarray(full(states).env.obs.depth)
    compile_s = time.perf_counter() - t0
    windows_of = {"full": _rates(full, states, ticks, windows),
                  "physics+mpc": _rates(advance, states.env, ticks, windows),
                  "camera": _rates(observe, states.env, ticks, windows),
                  "mpc": _rates(control_only, states.env.controls, ticks, windows),
                  "physics": _rates(lambda d: physics_only(states.env.scene, d), states.env.data, ticks, windows)}
    return {"batch": batch, "compile_s": compile_s, "full_range": (min(windows_of["full"]), max(windows_of["full"])),
            "open_loops": open_loops(full.as_text()), "depth": depth,
            **{k: float(np.median(v)) for k, v in windows_of.items()}}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--family", default="cluttered-easy")
    ap.add_argument("--batches", type=int, nargs="+", default=[16, 64, 256])
    ap.add_argument("--ticks", type=int, default=20)
    ap.add_argument("--windows", type=int, default=3, help="timed windows of --ticks each; medians reported")
    ap.add_argument("--quick", action="store_true", help="batch 16 only, 5 timed ticks")
    ap.add_argument("--mpc-unroll", action="store_true", help="MPC loops unrolled (MPCConfig.unroll)")
    ap.add_argument("--camera-traces", nargs="+", choices=camera.TRACES, default=["tiles"],
                    help="CameraConfig.trace values, each timed in this process")
    args = ap.parse_args(argv)
    batches, ticks = ([16], 5) if args.quick else (args.batches, args.ticks)
    dev = jax.devices()[0]
    print(f"device: {dev.platform} {dev.device_kind}   family: {args.family}   jax {jax.__version__}   "
          f"MPC unrolled: {args.mpc_unroll}")
    print(f"medians of {args.windows} windows of {ticks} ticks")
    print(f"{'batch':>6} {'camera':>7} {'ticks/s':>9} {'ratio':>6} {'same depth':>10} {'range':>15} {'env steps/s':>12} "
          f"{'phys+mpc ticks/s':>17} {'camera ticks/s':>15} {'mpc ticks/s':>12} {'physics ticks/s':>16} {'compile s':>10} "
          f"{'open loops':>10}")
    for b in batches:
        first = None
        for trace in args.camera_traces:
            r = bench(args.family, b, ticks, args.mpc_unroll, args.windows, trace)
            if first is None:
                first = r
            same = "yes" if np.array_equal(r["depth"], first["depth"]) else "no"
            lo, hi = r["full_range"]
            print(f"{b:>6} {trace:>7} {r['full']:>9.2f} {r['full'] / first['full']:>5.2f}x {same:>10} {f'{lo:.1f}-{hi:.1f}':>15} "
                  f"{r['full'] * b:>12.1f} {r['physics+mpc']:>17.2f} {r['camera']:>15.2f} {r['mpc']:>12.2f} "
                  f"{r['physics']:>16.2f} {r['compile_s']:>10.1f} {r['open_loops']:>10}", flush=True)


if __name__ == "__main__":
    main()
