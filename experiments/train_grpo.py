"""GRPO fine-tuning of a NavDP policy (Algorithm 1).

    python -m experiments.train_grpo --preset tiny --out runs/tiny
    python -m experiments.train_grpo --preset paper --policy navdp.ckpt --out runs/paper [--resume]
    python -m experiments.train_grpo --preset paper --out runs/paper --max-minutes 9   # then --resume
    python -m experiments.train_grpo --preset paper --dry-run

Exit status: 0 when every iteration is done, 3 (``UNFINISHED``) when ``--max-minutes`` stopped the
run first (``--resume`` goes on), 1 on an error (a diverged run keeps its best checkpoint).
"""
from __future__ import annotations

import argparse
import sys
import time

from jaxnav import train
from jaxnav.cli import input_errors
from jaxnav.runlog import MetricsLog

UNFINISHED = 3


def parse(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description="GRPO fine-tuning of a NavDP diffusion policy")
    ap.add_argument("--preset", choices=sorted(train.TRAIN_PRESETS), default="tiny")
    ap.add_argument("--policy", help="NavDP .ckpt, converted dir, or earlier run dir (default: random init)")
    ap.add_argument("--out", default="runs/grpo", help="run directory")
    ap.add_argument("--resume", action="store_true", help="continue the run in --out (with its own policy unless --policy names the same parameters)")
    ap.add_argument("--max-minutes", type=float,
                    help="stop after this long, mid-iteration if need be (its collection is snapshotted); --resume goes on")
    ap.add_argument("--dry-run", action="store_true", help="print the trainable parameter count and exit")
    ap.add_argument("--iterations", type=int)
    ap.add_argument("--episodes", type=int, help="episodes collected per iteration")
    ap.add_argument("--num-envs", type=int)
    ap.add_argument("--freeze", choices=["FT2", "FT5", "FT-All"])
    ap.add_argument("--seed", type=int)
    ap.add_argument("--old-logp", choices=["stored", "recomputed"],
                    help="the ratio's denominator: the sampler's stored log-likelihood (default) or "
                         "recomputed by the update under the collecting parameters")
    return ap.parse_args(argv)


def config_from(args) -> train.TrainConfig:
    overrides = {k: v for k, v in {
        "iterations": args.iterations, "seed": args.seed, "collect__episodes": args.episodes,
        "collect__num_envs": args.num_envs, "grpo__freeze": args.freeze,
        "grpo__old_logp": args.old_logp}.items() if v is not None}
    return train.replace_nested(train.TRAIN_PRESETS[args.preset](), **overrides)


def main(argv=None) -> int:
    args = parse(argv)
    cfg = config_from(args)
    if args.dry_run:
        print(f"preset {args.preset}: policy {cfg.policy}, {cfg.grpo.freeze} trains "
              f"{train.trainable_count(cfg):,} parameters")
        return 0
    try:
        deadline = None if args.max_minutes is None else time.monotonic() + 60 * args.max_minutes
        with input_errors():
            records = train.train(cfg, args.out, policy=args.policy, resume=args.resume, deadline=deadline)
    except train.TrainingDiverged as e:
        sys.exit(f"error: training stopped: {e} (best checkpoint kept in {args.out}/best)")
    for r in records:
        print(f"iteration {r['iteration']}: mean_reward {r['mean_reward']:.3f}  "
              f"SR {r.get('success_rate', float('nan')):.2f}  best_score {r['best_score']:.3f}")
    done = {r["iteration"] for r in MetricsLog(args.out, tensorboard=False).read()}
    if len(done) < cfg.iterations:
        print(f"stopped after {len(done)} of {cfg.iterations} iterations: --resume continues")
        return UNFINISHED
    return 0


if __name__ == "__main__":
    sys.exit(main())
