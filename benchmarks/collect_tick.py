"""Where a GRPO collection tick goes: the sampler, the reward, the env step, against the whole tick.

    python -m benchmarks.collect_tick --preset paper --policy pretrained:navdp_small   # the main result's tick (GPU)
    python -m benchmarks.collect_tick --preset tiny --ticks 1                          # CPU smoke
    python -m benchmarks.collect_tick --preset paper --trace $OUT/trace   # + a profiler trace of 2 whole ticks
    python -m benchmarks.collect_tick --preset paper --num-envs 64        # how a tick scales with the batch

Builds the preset's collector for its first window of scenes (the envs, programs and padding a
training run uses) and times, each compiled alone and run ``--ticks`` times on the same state:
the whole tick (`jaxnav.collect.make_tick`: sampling with the chain's log-probs, the candidates'
rewards from the depth images, the executed pick and the env step), the sampler alone, the
reward alone (`jaxnav.collect.candidate_rewards`: occupancy grids and terms) on the sampler's
candidates, and the env step alone with a fixed trajectory. The parts' sum against the whole
says how much the tick loses outside them (dispatch, launch overhead, what fusion across the
parts saves). Throughput is observation groups per second (B envs per tick).
"""
from __future__ import annotations

import time
from pathlib import Path

import jax
import jax.numpy as jnp

from benchmarks.collection import parser, preset
from benchmarks.eval_tick import AHEAD, summarize_trace, time_calls
from benchmarks.sampling import report
from jaxnav import sampler, train
from jaxnav.collect import Collector, candidate_rewards, policy_observation

PARTS = ("tick", "sampler", "reward", "env step")


def bench(cfg: train.TrainConfig, policy: str | None, ticks: int, trace: str | None = None) -> dict:
    """{part: (first call s, median s)} of one window's tick and its parts, plus ``envs`` and ``device``."""
    pcfg, params, source = train.initial_policy(cfg, policy)
    c = cfg.collect
    collector = Collector(pcfg, c, cfg.reward, cfg.grpo, pool=cfg.scene_pool)
    env, reset, tick, scene_batch, pools = collector.programs(cfg.scenes_for(0))
    device = jax.devices()[0]
    params = jax.device_put(params, device)
    state = jax.device_put(reset(jax.random.split(jax.random.key(0), c.num_envs), scene_batch, pools), device)
    key = jax.random.key(1)
    noise = sampler.draw_noise(key, pcfg, c.num_envs, pcfg.num_samples)
    sample = jax.jit(lambda p, o, z: sampler.sample(p, pcfg, policy_observation(o, pcfg), z, precision=c.precision,
                                                     std_floor=cfg.grpo.std_floor))
    samples = sample(params, state.obs, noise)
    rewards = jax.jit(lambda s, o: candidate_rewards(s, o, cfg.reward))
    step = jax.jit(env.step)
    ahead = jnp.broadcast_to(AHEAD, (c.num_envs, *AHEAD.shape))
    parts = {"tick": lambda: tick(params, state, key), "sampler": lambda: sample(params, state.obs, noise),
             "reward": lambda: rewards(samples, state.obs), "env step": lambda: step(state, ahead)}
    out = {"envs": c.num_envs, "device": device.device_kind, "source": source,
           **{name: time_calls(fn, ticks) for name, fn in parts.items()}}
    if trace:
        with jax.profiler.trace(trace, create_perfetto_trace=True):
            for _ in range(2):
                jax.block_until_ready(parts["tick"]())
    return out


def table(r: dict, preset: str, ticks: int) -> list[str]:
    """The Markdown section of one `bench` result."""
    whole = r["tick"][1]
    lines = [f"### Collection tick, preset `{preset}`, policy `{r['source']}` on {r['device']} ({time.strftime('%Y-%m-%d')})",
             "", f"{r['envs']} envs, median of {ticks} calls after the compiling one.", "",
             "| part | first call s | ms / tick | share of the tick | groups/s |", "|---|---|---|---|---|"]
    for name in PARTS:
        first, median = r[name]
        lines.append(f"| {name} | {first:.1f} | {1e3 * median:.2f} | {median / whole:.2f} | {r['envs'] / median:.0f} |")
    rest = whole - sum(r[name][1] for name in PARTS[1:])
    lines += ["", f"The whole tick minus its three parts: {1e3 * rest:+.2f} ms ({rest / whole:+.2f} of the tick; "
                  "negative when running the parts together saves time)."]
    return lines


def main(argv=None):
    ap = parser(__doc__)
    ap.add_argument("--ticks", type=int, default=20)
    ap.add_argument("--trace", help="directory for a profiler trace of two whole ticks (Perfetto JSON)")
    args = ap.parse_args(argv)
    if args.ticks < 1:
        ap.error(f"--ticks must be at least 1, got {args.ticks}")
    r = bench(preset(args), args.policy, args.ticks, args.trace)
    lines = table(r, args.preset, args.ticks)
    for path in sorted(Path(args.trace).rglob("perfetto_trace.json.gz")) if args.trace else []:
        lines += ["", f"Longest events of two whole ticks ({path.name}):", "", "| event | total ms | count |",
                  "|---|---|---|"] + [f"| {name[:90]} | {ms:.2f} | {count} |" for name, ms, count in summarize_trace(path)]
    report(lines, args.write)


if __name__ == "__main__":
    main()
