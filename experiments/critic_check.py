"""How well a policy's critic picks out the colliding trajectories of expert data.

    python -m experiments.critic_check --data data/expert [--policy DIR] [--samples 512] [--out check.json]

On samples of a pretraining dataset (``experiments.pretrain collect``; drawn with replacement,
as in training) it scores each expert trajectory and one perturbation of it (the pairs the
critic is trained on) and labels them from the true scene map: a hit by the body (a waypoint
within the robot's half-width of an obstacle) and a hit by the centre alone (a waypoint inside
an occupied cell; the shipped navdp_small's label), turn commands where the robot stands
(``pretrain.in_place``). It prints the hit rates and, for each kind
of hit, the AUC with which a low critic value flags it (0.5: no better than chance), over all
pairs and among the perturbed ones alone (there expert-likeness cannot give hits away), and the
rank correlation of the critic with the training label.
"""
from __future__ import annotations

import argparse
import json
import sys

import jax
import numpy as np
from scipy import stats

from jaxnav import pretrain, pretrained, train
from jaxnav.fileio import atomic_write_json

HITS = {"body": pretrain.BODY_HALF_WIDTH, "centre": 0.0}  # collision_radius of each kind of hit


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="pretraining dataset directory")
    ap.add_argument("--policy", help="policy source (default: the shipped navdp_small)")
    ap.add_argument("--samples", type=int, default=512)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="write the figures here as JSON")
    return ap.parse_args(argv)


def auc_low_flags(score, positive) -> float:
    """P(score of a positive < score of a negative), ties counted half (Mann-Whitney)."""
    pos, neg = score[positive], score[~positive]
    if pos.size == 0 or neg.size == 0:
        return float("nan")
    return float(stats.mannwhitneyu(neg, pos).statistic / (pos.size * neg.size))


def pairs(params, cfg, data, grids, samples: int, batch: int, seed: int) -> dict:
    """Critic, training label and hits ([N, 2]: expert, perturbed) of ``samples`` dataset samples."""
    pcfg = pretrain.PretrainConfig(batch=batch, seed=seed)
    dgrids = pretrain.device_grids(grids)
    label_check = pretrain.make_critic_check(cfg, pcfg)
    hit_checks = {k: pretrain.make_critic_check(cfg, pcfg.replace(collision_radius=r, clearance_weight=0.0,
                                                                  collision_penalty=1.0)) for k, r in HITS.items()}
    out = {"critic": [], "label": [], **{k: [] for k in HITS}}
    for step in range(-(-samples // batch)):
        b = pretrain.batch_at(data, step, batch, seed)
        key = jax.random.fold_in(jax.random.key(seed), step)
        critic, label = label_check(params, b, key, dgrids)
        out["critic"].append(np.asarray(critic))
        out["label"].append(np.asarray(label))
        for k, check in hit_checks.items():
            out[k].append(-np.asarray(check(params, b, key, dgrids)[1]) > 0.5)
    return {k: np.concatenate(v)[:samples] for k, v in out.items()}


def figures(p: dict) -> dict:
    critic, label = p["critic"].ravel(), p["label"].ravel()
    rho = stats.spearmanr(critic, label).statistic if np.ptp(critic) > 0 and np.ptp(label) > 0 else float("nan")
    return {"pairs": int(p["critic"].shape[0]),
            "critic_min": float(critic.min()), "critic_median": float(np.median(critic)),
            "label_spearman": float(rho),
            **{f"hit_rate_{k}_{w}": float(p[k][:, i].mean()) for k in HITS for i, w in enumerate(("expert", "perturbed"))},
            **{f"auc_{k}": auc_low_flags(critic, p[k].ravel()) for k in HITS},
            **{f"auc_{k}_perturbed": auc_low_flags(p["critic"][:, 1], p[k][:, 1]) for k in HITS}}


def main(argv=None) -> int:
    args = parse(argv)
    source = args.policy or str(pretrained.path())
    cfg, params = train._base_policy(source)
    data, grids = pretrain.load_dataset(args.data)
    result = {"policy": source, "data": args.data, "seed": args.seed,
              **figures(pairs(params, cfg, data, grids, args.samples, args.batch, args.seed))}
    if args.out:
        atomic_write_json(args.out, result)
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
