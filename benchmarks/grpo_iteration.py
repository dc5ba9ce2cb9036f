"""Wall time of whole GRPO iterations (collection + update), split into the two.

Runs the training loop for ``--iterations`` iterations and reports the last one, so that
compilation (in the first) stays out of the figures. Collection throughput is observation
groups per second (B envs x ticks, each group G candidates sampled, scored and one
executed); update throughput is groups per second per epoch.

    python -m benchmarks.grpo_iteration --preset paper --episodes 32 --num-envs 16 --max-time 20   # GPU
    python -m benchmarks.grpo_iteration --preset paper --policy jaxnav/pretrained/navdp_small   # the main result's run
    python -m benchmarks.grpo_iteration --preset tiny   # CPU smoke
"""
from __future__ import annotations

import argparse
import tempfile
import time

import jax

from benchmarks.sampling import peak_memory_gib, report
from jaxnav import train


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=sorted(train.TRAIN_PRESETS), default="tiny")
    ap.add_argument("--iterations", type=int, default=2)
    ap.add_argument("--policy", help="policy source (checkpoint, run dir, pretrained:NAME, random:PRESET:SEED); default: "
                                     "the preset's policy with random weights")
    ap.add_argument("--episodes", type=int)
    ap.add_argument("--num-envs", type=int)
    ap.add_argument("--max-time", type=float, help="episode timeout, s")
    ap.add_argument("--write", action="store_true", help="append the table to benchmarks/RESULTS.md")
    args = ap.parse_args(argv)
    overrides = {k: v for k, v in {"collect__episodes": args.episodes, "collect__num_envs": args.num_envs,
                                   "collect__max_episode_time": args.max_time}.items() if v is not None}
    cfg = train.replace_nested(train.TRAIN_PRESETS[args.preset](), iterations=args.iterations, **overrides)
    with tempfile.TemporaryDirectory() as run_dir:
        t0 = time.perf_counter()
        records = train.train(cfg, run_dir, policy=args.policy)
        total = time.perf_counter() - t0
    r = records[-1]
    c = cfg.collect
    epochs_groups = r["groups"] * cfg.grpo.epochs
    policy = args.policy or f"random {cfg.policy}"
    lines = [f"### GRPO iteration, preset `{args.preset}`, policy `{policy}` on {jax.devices()[0].device_kind} ({time.strftime('%Y-%m-%d')})",
             "", f"{c.episodes} episodes/iteration, {c.num_envs} envs, timeout {c.max_episode_time:g} s, G = "
             f"{train.policy_preset(cfg.policy).num_samples}, {cfg.grpo.freeze}, K' = {cfg.grpo.k_prime}; "
             f"figures of iteration {r['iteration']} (iteration 0 includes compilation; whole run {total:.0f} s).", "",
             "| groups | ticks | collect s | collect groups/s | update s | update groups/s/epoch | peak GiB |",
             "|---|---|---|---|---|---|---|",
             f"| {r['groups']} | {r['ticks']} | {r['collect_time_s']:.1f} | {r['groups'] / r['collect_time_s']:.1f} | "
             f"{r['update_time_s']:.1f} | {epochs_groups / r['update_time_s']:.1f} | "
             f"{peak_memory_gib() or float('nan'):.2f} |"]
    report(lines, args.write)


if __name__ == "__main__":
    main()
