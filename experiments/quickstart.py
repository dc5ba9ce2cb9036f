"""Quickstart: the shipped pretrained policy, evaluated before and after a short GRPO fine-tune.

    python -m experiments.quickstart [--out runs/quickstart]          # about 10-11 min on a slow 2-core CPU (9 min 42 s, 11 min 7 s measured)
    python -m experiments.quickstart --iterations 2 --eval-episodes 4 --train-episodes 4 --num-envs 4  # longer
    python -m experiments.quickstart --tiny --max-time 1               # minutes: the code path only

Loads ``jaxnav/pretrained/navdp_small`` (or ``--policy``), evaluates it on held-out scenes,
fine-tunes it with GRPO (FT5) on a small pool of training scenes, evaluates the fine-tuned
policy on the same episodes and seeds, and writes ``OUT/summary.json`` (``{"before": ...,
"after": ...}`` with ``success_rate``, ``spl``, ``collisions_per_episode``), ``OUT/summary.md``,
``OUT/before_after.png``, the training run (``OUT/train``: metrics.jsonl, metrics.png,
checkpoints) and trajectory-bundle pictures (``OUT/before``, ``OUT/after``). A few short
episodes: a smoke run, not a result.
"""
from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import time
from pathlib import Path

from jaxnav import evaluate, pretrained, train
from jaxnav.cli import input_errors
from jaxnav.collect import CollectConfig
from jaxnav.fileio import atomic_write_json, atomic_write_text
from jaxnav.grpo import GRPOConfig
from jaxnav.update import UpdateConfig

METRICS = ("success_rate", "spl", "collisions_per_episode")
SHORT = "?distance=2-4"  # short start-goal pairs so that episodes end within the smoke run's timeout
EVAL_SCENES = tuple(f"cluttered-hard:{i}{SHORT}" for i in (100, 101))  # held out (evaluate.UNSEEN)
TRAIN_SCENES = tuple(f"cluttered-hard:{i}{SHORT}" for i in (0, 1))  # from the paper preset's pool


def parse(argv=None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description="before/after GRPO smoke run of the shipped NavDP policy")
    ap.add_argument("--out", default="runs/quickstart")
    ap.add_argument("--policy", help="policy source (default: the shipped navdp_small)")
    ap.add_argument("--eval-scenes", default=",".join(EVAL_SCENES))
    ap.add_argument("--train-scenes", default=",".join(TRAIN_SCENES))
    ap.add_argument("--eval-episodes", type=int, default=1, help="episodes per evaluation scene")
    ap.add_argument("--seed", type=int, default=1234, help="evaluation seed")
    ap.add_argument("--max-time", type=float, default=12.0, help="episode timeout, s")
    ap.add_argument("--iterations", type=int, default=1, help="GRPO iterations")
    ap.add_argument("--train-episodes", type=int, default=2, help="episodes collected per iteration")
    ap.add_argument("--num-envs", type=int, default=2)
    ap.add_argument("--store-every", type=int, default=3, help="store every k-th tick's groups for the update")
    ap.add_argument("--tiny", action="store_true",
                    help="the tiny training preset (and, without --policy, a random tiny policy): the code path only")
    return ap.parse_args(argv)


def configs(args) -> tuple[train.TrainConfig, evaluate.EvalConfig]:
    """The short fine-tune and the evaluation of this run (``--tiny``: the tiny training preset)."""
    ecfg = evaluate.EvalConfig(episodes_per_scene=args.eval_episodes, max_episode_time=args.max_time, pictures=1)
    if args.tiny:
        return dataclasses.replace(train.tiny(), iterations=args.iterations), ecfg
    scenes = tuple(s for s in args.train_scenes.split(",") if s)
    cfg = train.TrainConfig(
        iterations=args.iterations, scene_pool=scenes, window=len(scenes),
        collect=CollectConfig(episodes=args.train_episodes, num_envs=args.num_envs, store_every=args.store_every,
                              max_episode_time=args.max_time, episodes_per_scene=8, precision="float32"),
        # lr 10x the paper's, so that one short iteration moves the policy
        grpo=GRPOConfig(lr=1e-4, minibatch_groups=16, epochs=1, capacity_episodes=16),
        update=UpdateConfig(micro_groups=8, precision="float32"), eval_every=2, eval_groups=16, best_window=3)
    return cfg, ecfg


def table(before: dict, after: dict, episodes: int) -> str:
    rows = ["| policy | episodes | SR | SPL | collisions / episode |", "|---|---|---|---|---|"]
    for name, m in (("pretrained", before), ("GRPO-FT5", after)):
        rows.append(f"| {name} | {episodes} | {m['success_rate']:.3f} | {m['spl']:.3f} | "
                    f"{m['collisions_per_episode']:.2f} |")
    return ("Smoke run (few short episodes, one seed): checks the pipeline, not a result.\n\n"
            + "\n".join(rows) + "\n")


def plot(summary: dict, out_png: Path) -> None:
    """Bar chart of the before/after metrics."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(METRICS), figsize=(3 * len(METRICS), 3))
    for ax, k in zip(axes, METRICS):
        ax.bar(["pretrained", "GRPO-FT5"], [summary["before"][k], summary["after"][k]], color=["#888", "#2a7"])
        ax.set_title(k)
    fig.suptitle(f"smoke run: {summary['episodes']} episodes, seed {summary['seed']}")
    fig.tight_layout()
    fig.savefig(out_png, dpi=90)
    plt.close(fig)


def run(args, source: str, pcfg, params) -> dict:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cfg, ecfg = configs(args)
    specs = tuple(s for s in args.eval_scenes.split(",") if s)
    for part in ("before", "train", "after"):  # a fresh run: nothing of an earlier one in the same --out
        shutil.rmtree(out / part, ignore_errors=True)
    for name in ("summary.json", "summary.md", "before_after.png"):
        (out / name).unlink(missing_ok=True)
    t0 = time.perf_counter()
    before = evaluate.evaluate(params, pcfg, specs, [args.seed], ecfg, out / "before")["mean"]
    train.train(cfg, out / "train", policy=source)
    _, tuned = train.load_run_policy(out / "train")
    after = evaluate.evaluate(tuned, pcfg, specs, [args.seed], ecfg, out / "after")["mean"]
    summary = {"before": {k: before[k] for k in METRICS}, "after": {k: after[k] for k in METRICS},
               "policy": source, "eval_scenes": list(specs), "episodes": len(specs) * args.eval_episodes,
               "seed": args.seed, "wall_time_s": time.perf_counter() - t0, "smoke_run": True}
    atomic_write_text(out / "summary.md", table(summary["before"], summary["after"], summary["episodes"]))
    plot(summary, out / "before_after.png")
    atomic_write_json(out / "summary.json", summary)  # last: its presence marks a finished run
    return summary


def main(argv=None) -> int:
    args = parse(argv)
    if args.tiny and args.policy is None:
        args.policy = "random:tiny:0"
    with input_errors(f"cannot load policy {args.policy or 'navdp_small (shipped)'}"):
        source = args.policy or str(pretrained.path())
        pcfg, params = train._base_policy(source)
    with input_errors():
        summary = run(args, source, pcfg, params)
    print(table(summary["before"], summary["after"], summary["episodes"]))
    print(f"wrote {Path(args.out) / 'summary.json'} ({summary['wall_time_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
