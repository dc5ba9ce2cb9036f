"""Evaluate a policy on fixed start/goal episodes of seen (training pool) or unseen scenes.

    python -m experiments.evaluate --policy runs/paper --scenes unseen --seeds 1234,42,10 --out eval/unseen
    python -m experiments.evaluate --preset tiny --scenes seen --episodes 2 --max-time 5 --out eval/tiny
"""
from __future__ import annotations

import argparse
import dataclasses
import sys

from jaxnav import evaluate, sampler, train
from jaxnav.cli import input_errors


def parse(argv=None):
    ap = argparse.ArgumentParser(description="SR / SPL / collisions of a NavDP policy on fixed episodes")
    ap.add_argument("--policy", help="NavDP .ckpt, converted dir or training run dir (default: random --preset)")
    ap.add_argument("--preset", default="navdp", help="policy preset for a random policy")
    ap.add_argument("--scenes", default="unseen",
                    help="seen | unseen (cluttered-hard) | home-seen | home-unseen | comma-separated scene specs")
    ap.add_argument("--seeds", default="1234,42,10")
    ap.add_argument("--episodes", type=int, default=8, help="episodes per scene")
    ap.add_argument("--max-time", type=float, default=120.0, help="episode timeout, s")
    ap.add_argument("--no-stop-rule", action="store_true")
    ap.add_argument("--precision", default=evaluate.EvalConfig.precision, choices=sorted(sampler.PRECISIONS),
                    help="the sampler's (the main result evaluates in bf16 on the GPU)")
    ap.add_argument("--min-batch", type=int, default=evaluate.EvalConfig.min_batch,
                    help="smallest batch the running episodes are packed into as others end (>= envs: never)")
    ap.add_argument("--out", default="eval")
    return ap.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    specs = evaluate.SPLITS.get(args.scenes) or tuple(s for s in args.scenes.split(",") if s)
    with input_errors("--seeds wants comma-separated integers"):
        seeds = [int(s) for s in args.seeds.split(",")]
    cfg = dataclasses.replace(evaluate.EvalConfig(), episodes_per_scene=args.episodes, max_episode_time=args.max_time,
                              stop_threshold=None if args.no_stop_rule else evaluate.EvalConfig.stop_threshold,
                              precision=args.precision, min_batch=args.min_batch)
    source = args.policy or f"random:{args.preset}:0"
    with input_errors(f"cannot load policy {source}"):
        pcfg, params = train._base_policy(source)
    with input_errors():
        summary = evaluate.evaluate(params, pcfg, specs, seeds, cfg, args.out)
    print(evaluate.markdown(summary, f"{args.scenes}: {source}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
