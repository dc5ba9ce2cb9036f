"""Where a GRPO collection tick goes: the sampler, the reward, the env step, against the whole tick.

    python -m benchmarks.collect_tick --preset paper --policy pretrained:navdp_small   # the main result's tick (GPU)
    python -m benchmarks.collect_tick --preset tiny --ticks 1                          # CPU smoke
    python -m benchmarks.collect_tick --preset paper --trace $OUT/trace   # + a profiler trace of 2 whole ticks
    python -m benchmarks.collect_tick --preset paper --num-envs 64        # how a tick scales with the batch
    python -m benchmarks.collect_tick --preset paper --advance 200        # timed mid-collection, not at reset
    python -m benchmarks.collect_tick --preset paper --precision tf32-reduce   # another sampler precision

Builds the preset's collector for its first window of scenes (the envs, programs and padding a
training run uses) and times, each compiled alone and run ``--ticks`` times on the same state:
the whole tick (`jaxnav.collect.make_tick`: sampling with the chain's log-probs, the candidates'
rewards from the depth images, the executed pick and the env step), the sampler alone (on the
tick's own noise), the reward alone (`jaxnav.collect.candidate_rewards`: occupancy grids and
terms) on the sampler's candidates, and the env step alone with a fixed trajectory, from the
same state each call. The whole tick minus the three parts is what the tick does outside them
(drawing the noise, the pick and gather, the stored groups' casts) less what one program
saves against three (two dispatches, fusion across the parts, outputs such as the chain's
noise the tick drops). Throughput is observation groups per second (B envs per tick).

``--advance N`` first runs the tick N times from the reset (the executed picks move the robots;
ended episodes restart as in a collection) and times every part from the state reached: robots
in motion, some in contact, whose physics and MPC loops may run longer than at the reset.
"""
from __future__ import annotations

import functools
import sys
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


def parts(cfg: train.TrainConfig, policy: str | None, advance: int = 0) -> tuple[dict, dict, dict]:
    """({part: zero-argument call} of one window's tick and its parts, {part: a call to make
    before timing it}, {envs, device, source, advance}), on the state ``advance`` ticks after the reset.

    The sampler part draws the tick's own noise, so its candidates, and the reward part's
    rewards made from them, are the tick's."""
    pcfg, params, source = train.initial_policy(cfg, policy)
    c = cfg.collect
    env, reset, tick, scene_batch, pools = Collector(pcfg, c, cfg.reward, cfg.grpo, pool=cfg.scene_pool).programs(
        cfg.scenes_for(0))
    device = jax.devices()[0]
    params = jax.device_put(params, device)
    state = jax.device_put(reset(jax.random.split(jax.random.key(0), c.num_envs), scene_batch, pools), device)
    advance_key = jax.random.key(2)
    for t in range(advance):
        state = tick(params, state, jax.random.fold_in(advance_key, t))[0]
    key = jax.random.key(1)
    noise = sampler.draw_noise(jax.random.split(key)[0], pcfg, c.num_envs, pcfg.num_samples)  # the tick's k_noise
    sample = jax.jit(lambda p, o, z: sampler.sample(p, pcfg, policy_observation(o, pcfg), z, precision=c.precision,
                                                     std_floor=cfg.grpo.std_floor))
    rewards = jax.jit(lambda s, o: candidate_rewards(s, o, cfg.reward))
    step = jax.jit(env.step)
    ahead = jnp.broadcast_to(AHEAD, (c.num_envs, *AHEAD.shape))
    samples = functools.cache(lambda: sample(params, state.obs, noise))
    calls = {"tick": lambda: tick(params, state, key), "sampler": lambda: sample(params, state.obs, noise),
             "reward": lambda: rewards(samples(), state.obs), "env step": lambda: step(state, ahead)}
    return calls, {"reward": samples}, {"envs": c.num_envs, "device": device.device_kind, "source": source,
                                            "advance": advance, "precision": c.precision}


def bench(cfg: train.TrainConfig, policy: str | None, ticks: int, trace: str | None = None,
          advance: int = 0) -> dict:
    """{part: (first call s incl. compiling, median s)} of `parts`, each printed as it is timed
    (a call cut off by its time limit keeps those), plus ``envs``, ``device``, ``source`` and ``advance``."""
    calls, before, out = parts(cfg, policy, advance)
    for name, fn in calls.items():
        if name in before:  # e.g. the reward's candidates: its first call then compiles the reward alone
            jax.block_until_ready(before[name]())
        out[name] = time_calls(fn, ticks)
        print(f"{name}: first call {out[name][0]:.1f} s, median {1e3 * out[name][1]:.2f} ms", file=sys.stderr, flush=True)
    if trace:
        with jax.profiler.trace(trace, create_perfetto_trace=True):
            for _ in range(2):
                jax.block_until_ready(calls["tick"]())
    return out


def table(r: dict, preset: str, ticks: int) -> list[str]:
    """The Markdown section of one `bench` result."""
    whole = r["tick"][1]
    lines = [f"### Collection tick, preset `{preset}`, policy `{r['source']}` on {r['device']} ({time.strftime('%Y-%m-%d')})",
             "", f"{r['envs']} envs, precision {r['precision']}, median of {ticks} calls after the compiling one, "
                 + (f"from the state {r['advance']} ticks after the reset (the tick compiled while advancing, so its "
                    "first call is a compiled one)." if r["advance"] else "from the reset state."),
             "",
             "| part | first call s | ms / tick | share of the tick | groups/s |", "|---|---|---|---|---|"]
    for name in PARTS:
        first, median = r[name]
        lines.append(f"| {name} | {first:.1f} | {1e3 * median:.2f} | {median / whole:.2f} | {r['envs'] / median:.0f} |")
    rest = whole - sum(r[name][1] for name in PARTS[1:])
    lines += ["", f"The whole tick minus its three parts: {1e3 * rest:+.2f} ms ({rest / whole:+.2f} of the tick): "
                  "the noise draw, pick and casts outside the parts, less what one program saves against three."]
    return lines


def main(argv=None):
    ap = parser(__doc__)
    ap.add_argument("--ticks", type=int, default=20)
    ap.add_argument("--trace", help="directory for a profiler trace of two whole ticks (Perfetto JSON)")
    ap.add_argument("--advance", type=int, default=0, help="ticks to run from the reset before timing (default 0)")
    ap.add_argument("--precision", choices=sorted(sampler.PRECISIONS),
                    help="the sampler's precision, the update's alike (and, for bf16, old_logp 'recomputed', "
                         "as a run needs; default: the preset's)")
    args = ap.parse_args(argv)
    if args.ticks < 1:
        ap.error(f"--ticks must be at least 1, got {args.ticks}")
    if args.advance < 0:
        ap.error(f"--advance must be at least 0, got {args.advance}")
    cfg = preset(ap, args)
    if args.precision is not None:
        # as a run would set it: a bf16 collection needs the update to recompute the old log-probs
        old_logp = "recomputed" if args.precision.startswith("bf16") else cfg.grpo.old_logp
        cfg = train.replace_nested(cfg, collect__precision=args.precision, update__precision=args.precision,
                                   grpo__old_logp=old_logp)
    r = bench(cfg, args.policy, args.ticks, args.trace, args.advance)
    lines = table(r, args.preset, args.ticks)
    for path in sorted(Path(args.trace).rglob("perfetto_trace.json.gz")) if args.trace else []:
        lines += ["", f"Longest events of two whole ticks ({path.name}):", "", "| event | total ms | count |",
                  "|---|---|---|"] + [f"| {name[:90]} | {ms:.2f} | {count} |" for name, ms, count in summarize_trace(path)]
    report(lines, args.write)


if __name__ == "__main__":
    main()
