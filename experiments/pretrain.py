"""Imitation pretraining of a NavDP policy on geodesic-expert data.

    python -m experiments.pretrain collect --scenes cluttered-easy:0,cluttered-easy:1 --envs 8 --ticks 400 --out data/expert
    python -m experiments.pretrain train --data data/expert --out runs/pretrain --policy tiny --preset small [--resume]
    python -m experiments.pretrain export --run runs/pretrain --out converted/   # params only, for load_policy
    python -m experiments.pretrain refit-critic --data data/expert --policy pretrained:navdp_small --out refit/
"""
from __future__ import annotations

import argparse
import json
import sys

from jaxnav import critic_fit, pretrain
from jaxnav.cli import input_errors
from jaxnav.config import POLICY_PRESETS, policy_preset
from jaxnav.critic_fit import RefitConfig


def parse(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description="NavDP imitation pretraining")
    sub = ap.add_subparsers(dest="command", required=True)
    c = sub.add_parser("collect", help="drive batched envs with the expert and write .npz shards "
                                       "(a killed collection, run again with the same flags, goes on from its last shard)")
    c.add_argument("--scenes", required=True, help="comma-separated scene specs")
    c.add_argument("--envs", type=int, default=8)
    c.add_argument("--ticks", type=int, default=200)
    c.add_argument("--out", required=True, help="data directory")
    c.add_argument("--policy", choices=sorted(POLICY_PRESETS), default="tiny",
                   help="policy preset whose image size and memory the data is stored at")
    c.add_argument("--episodes-per-scene", type=int, default=4)
    c.add_argument("--max-time", type=float, default=120.0)
    c.add_argument("--shard-ticks", type=int, default=50)
    c.add_argument("--seed", type=int, default=0)
    t = sub.add_parser("train", help="train (or resume) on a data directory")
    t.add_argument("--data", required=True)
    t.add_argument("--out", required=True, help="run directory")
    t.add_argument("--policy", choices=sorted(POLICY_PRESETS), default="tiny")
    t.add_argument("--preset", choices=sorted(pretrain.PRETRAIN_PRESETS), default="tiny")
    t.add_argument("--resume", action="store_true")
    t.add_argument("--steps", type=int)
    t.add_argument("--batch", type=int)
    t.add_argument("--lr", type=float)
    t.add_argument("--seed", type=int)
    t.add_argument("--precision", choices=["float32", "tf32", "bf16"])
    t.add_argument("--freeze-encoders", action="store_true")
    _label_flags(t)
    t.add_argument("--max-minutes", type=float, help="stop (checkpointed) after this long; --resume continues")
    r = sub.add_parser("refit-critic", help="re-fit a policy's critic head in closed form (ridge) on a data "
                                            "directory under today's label; nothing else changes (jaxnav.critic_fit)")
    r.add_argument("--data", required=True)
    r.add_argument("--policy", required=True, help="policy source (pretrained:navdp_small, a directory, ...)")
    r.add_argument("--out", required=True, help="converted policy directory to write")
    r.add_argument("--samples", type=int, default=RefitConfig.samples)
    r.add_argument("--ridge", type=float, default=RefitConfig.ridge)
    r.add_argument("--candidates", type=int, default=RefitConfig.candidates,
                   help="also fit on this many of the policy's own sampled candidates per observation")
    r.add_argument("--seed", type=int, default=RefitConfig.seed)
    r.add_argument("--overwrite", action="store_true")
    _label_flags(r)
    e = sub.add_parser("export", help="write a run's latest parameters as a converted policy directory")
    e.add_argument("--run", required=True, help="pretraining run directory")
    e.add_argument("--out", required=True)
    e.add_argument("--overwrite", action="store_true")
    return ap.parse_args(argv)


def _label_flags(p: argparse.ArgumentParser) -> None:
    p.add_argument("--collision-radius", type=float,
                   help="critic label: a point this close to an obstacle is a hit (m; 0: only inside one)")
    p.add_argument("--turns-as-paths", action="store_true",
                   help="critic label: score the expert's turn commands as the lines they draw (the shipped label)")
    p.add_argument("--path-samples", type=int,
                   help="critic label: points per segment of the path from the robot (0: the waypoints alone, the shipped label)")


def _label_overrides(args) -> dict:
    overrides = {k: v for k, v in {"collision_radius": args.collision_radius,
                                   "path_samples": args.path_samples}.items() if v is not None}
    return overrides | ({"turns_in_place": False} if args.turns_as_paths else {})


def collect(args) -> dict:
    cfg = policy_preset(args.policy)
    return pretrain.collect_expert(args.scenes.split(","), args.envs, args.ticks, args.out,
                                   image_size=cfg.image_size, memory=cfg.memory_size,
                                   episodes_per_scene=args.episodes_per_scene, max_time=args.max_time,
                                   shard_ticks=args.shard_ticks, seed=args.seed)


def train(args) -> dict:
    overrides = {k: v for k, v in {"steps": args.steps, "batch": args.batch, "lr": args.lr, "seed": args.seed,
                                   "precision": args.precision}.items() if v is not None} | _label_overrides(args)
    if args.freeze_encoders:
        overrides["train_encoders"] = False
    pcfg = pretrain.PRETRAIN_PRESETS[args.preset]().replace(**overrides)
    limit = None if args.max_minutes is None else 60 * args.max_minutes
    state = pretrain.pretrain(policy_preset(args.policy), pcfg, args.data, args.out, resume=args.resume,
                              time_limit_s=limit)
    return {"step": int(state.step), "run_dir": args.out}


def refit_critic(args) -> dict:
    label_cfg = pretrain.PretrainConfig().replace(**_label_overrides(args))
    rcfg = RefitConfig(samples=args.samples, ridge=args.ridge, candidates=args.candidates, seed=args.seed)
    return critic_fit.refit_policy(args.policy, args.data, args.out, label_cfg, rcfg, overwrite=args.overwrite)


COMMANDS = {"collect": collect, "train": train, "refit-critic": refit_critic,
            "export": lambda a: pretrain.export_policy(a.run, a.out, overwrite=a.overwrite)}


def main(argv=None) -> int:
    args = parse(argv)
    with input_errors():
        print(json.dumps(COMMANDS[args.command](args)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
