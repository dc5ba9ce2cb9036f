"""Where an evaluation tick goes: the policy (sampler) vs the environment, at the main result's batch.

    python -m benchmarks.eval_tick                                   # shipped navdp_small, seen split, bf16
    python -m benchmarks.eval_tick --policy random:tiny:0 --scenes cluttered-easy:0 --episodes 2 --ticks 2  # smoke
    python -m benchmarks.eval_tick --trace $OUT/trace     # + a profiler trace of 2 whole ticks (Perfetto JSON)
    python -m benchmarks.eval_tick --precisions bf16,bf16-cudnn   # + cuDNN fused attention, same run (GPU)

Builds the envs of an evaluation split (or of given scene specs) exactly as ``jaxnav.evaluate`` does (one env per
episode, ``episodes`` per scene), then times, each compiled alone and run ``ticks`` times:
the whole tick (sample, NavDP's pick with the stop rule, env step), the sampler alone on the
tick's observation, and the env step alone with a fixed trajectory. ``--trace DIR`` then records
two more whole ticks with ``jax.profiler`` (``DIR/**/perfetto_trace.json.gz``, kernel names and
times) for ``summarize_trace``.
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import gzip
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from jaxnav import evaluate, pretrained, sampler, train
from jaxnav.collect import policy_observation

AHEAD = jnp.stack([jnp.linspace(0.2, 4.8, 24), jnp.zeros(24), jnp.zeros(24)], -1)


def time_calls(fn, ticks: int) -> tuple[float, float]:
    """(first call incl. compilation, median of ``ticks`` later calls) in seconds."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(ticks):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return first, sorted(times)[len(times) // 2]


def summarize_trace(path, top: int = 25) -> list[tuple[str, float, int]]:
    """(name, total ms, count) of the ``top`` longest-running event names of a Perfetto JSON trace,
    device (GPU) events only when the trace has any."""
    events = json.loads(gzip.open(path).read())
    events = events["traceEvents"] if isinstance(events, dict) else events
    names = {e["pid"]: e.get("args", {}).get("name", "") for e in events if e.get("ph") == "M" and e.get("name") == "process_name"}
    complete = [e for e in events if e.get("ph") == "X" and "dur" in e]
    on_device = [e for e in complete if "/device:" in names.get(e["pid"], "")]
    total, count = collections.Counter(), collections.Counter()
    for e in on_device or complete:
        total[e["name"]] += e["dur"] / 1e3
        count[e["name"]] += 1
    return [(name, ms, count[name]) for name, ms in total.most_common(top)]


def bench(policy: str, scenes: str, episodes: int, precision: str, ticks: int, trace: str | None = None) -> dict:
    pcfg, params = train._base_policy(policy)
    cfg = dataclasses.replace(evaluate.EvalConfig(), episodes_per_scene=episodes, precision=precision, pictures=0)
    specs = evaluate.SPLITS.get(scenes) or tuple(scenes.split(","))
    pg, scenes, pools, reset, step = evaluate._setup(pcfg, tuple(specs), cfg)
    n = len(specs) * episodes
    device = jax.devices()[0]
    params = jax.device_put(params, device)
    states = jax.device_put(reset(jax.random.split(jax.random.key(0), n), scenes, pools), device)
    key = jax.random.key(1)
    noise = sampler.draw_noise(key, pcfg, n, pcfg.num_samples)
    sample = jax.jit(lambda p, o, z: sampler.sample(p, pcfg, policy_observation(o, pcfg), z, precision=precision))
    env_step = jax.jit(lambda s: jax.vmap(pg.step)(s, jnp.broadcast_to(AHEAD, (n, *AHEAD.shape))))
    every = jnp.arange(n)
    parts = {"tick": lambda: step(params, states, evaluate.draw_part_noise(key, pcfg, n, every)), "sampler": lambda: sample(params, states.obs, noise),
             "env step": lambda: env_step(states)}
    out = {"envs": n, "device": device.device_kind, **{k: time_calls(fn, ticks) for k, fn in parts.items()}}
    if trace:
        with jax.profiler.trace(trace, create_perfetto_trace=True):
            for _ in range(2):
                jax.block_until_ready(parts["tick"]())
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", help="default: the shipped navdp_small")
    ap.add_argument("--scenes", default="seen", help=f"a split ({', '.join(sorted(evaluate.SPLITS))}) or scene specs")
    ap.add_argument("--episodes", type=int, default=evaluate.SPLIT_EPISODES["seen"], help="per scene")
    ap.add_argument("--precisions", default="bf16")
    ap.add_argument("--ticks", type=int, default=10)
    ap.add_argument("--trace", help="directory for a profiler trace of two whole ticks (first precision)")
    args = ap.parse_args(argv)
    unknown = sorted(set(args.precisions.split(",")) - set(sampler.PRECISIONS))
    if unknown:
        ap.error(f"unknown precision(s) {unknown}: choose from {sorted(sampler.PRECISIONS)}")
    policy = args.policy or str(pretrained.path("navdp_small"))
    print("| envs | precision | part | first call s | ms / tick | env ticks/s | device |")
    print("|---|---|---|---|---|---|---|")
    for i, precision in enumerate(args.precisions.split(",")):
        try:  # an experimental mode (bf16-cudnn) that fails leaves the other rows standing
            r = bench(policy, args.scenes, args.episodes, precision, args.ticks, args.trace if i == 0 else None)
        except Exception as e:  # noqa: BLE001 - reported in the table, the run goes on
            print(f"| - | {precision} | failed: {type(e).__name__}: {str(e)[:300]} | | | | |", flush=True)
            continue
        for part in ("tick", "sampler", "env step"):
            first, median = r[part]
            print(f"| {r['envs']} | {precision} | {part} | {first:.1f} | {1e3 * median:.1f} | "
                  f"{r['envs'] / median:.0f} | {r['device']} |", flush=True)
    for path in sorted(Path(args.trace).rglob("perfetto_trace.json.gz")) if args.trace else []:
        print(f"\nLongest events of two ticks, {path}:\n| event | total ms | count |\n|---|---|---|")
        for name, ms, count in summarize_trace(path):
            print(f"| {name[:90]} | {ms:.2f} | {count} |")


if __name__ == "__main__":
    main()
