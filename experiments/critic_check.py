"""How well a policy's critic picks out the colliding trajectories of expert data.

    python -m experiments.critic_check --data data/expert [--policy DIR] [--samples 512] [--candidates 16] [--out check.json]

On samples of a pretraining dataset (``experiments.pretrain collect``; drawn with replacement,
as in training, from steps no run reaches) it scores each expert trajectory and one
perturbation of it (the pairs the critic is trained on) and labels them from the true scene map
along the path swept from the robot (``pretrain.swept``): a hit by the body (a point within the
robot's half-width of an obstacle) and a hit by the centre alone (a point inside an occupied
cell), turn commands where the robot stands (``pretrain.in_place``). It prints the hit rates
and, for each kind of hit, the AUC with which a low critic value flags it (0.5: no better than
chance), over all pairs and among the perturbed ones alone (there expert-likeness cannot give
hits away), and the rank correlation of the critic with the label it was trained on (its
``training.json``; today's default label for a policy without one). Then (``--candidates G``)
the same observations with the policy's own G sampled candidates, which differ far less than
those pairs: the hit rate of all candidates against that of the one NavDP follows (the highest
critic value), and the AUC within each group that has both hits and clear candidates.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import numpy as np
from scipy import stats

from jaxnav import pretrain, pretrained, sampler, train
from jaxnav.cli import input_errors
from jaxnav.fileio import atomic_write_json

HITS = {"body": pretrain.BODY_HALF_WIDTH, "centre": 0.0}  # collision_radius of each kind of hit


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True, help="pretraining dataset directory")
    ap.add_argument("--policy", help="policy source (default: the shipped navdp_small)")
    ap.add_argument("--samples", type=int, default=512)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--candidates", type=int, default=16,
                    help="also sample this many of the policy's own candidates per observation and check those (0: no)")
    ap.add_argument("--out", help="write the figures here as JSON")
    return ap.parse_args(argv)


def auc_low_flags(score, positive) -> float:
    """P(score of a positive < score of a negative), ties counted half (Mann-Whitney)."""
    pos, neg = score[positive], score[~positive]
    if pos.size == 0 or neg.size == 0:
        return float("nan")
    return float(stats.mannwhitneyu(neg, pos).statistic / (pos.size * neg.size))


FRESH = 10**6  # draws from steps no pretraining run reaches: not the batches a critic was fitted on


def training_label(source: str) -> tuple[pretrain.PretrainConfig, str]:
    """The label config a policy's critic was trained with (its ``training.json``) and where it came
    from; today's default label for a policy without one."""
    path = Path(source) / "training.json"
    if path.is_file():
        return pretrain.recorded_config(json.loads(path.read_text())["pretrain"]), str(path)
    return pretrain.PretrainConfig(), "default"


def pairs(params, cfg, data, grids, samples: int, batch: int, seed: int,
          label_cfg: pretrain.PretrainConfig | None = None) -> dict:
    """Critic, training label (``label_cfg``'s; default today's) and hits ([N, 2]: expert,
    perturbed) of ``samples`` dataset samples. Hits are judged along the swept path."""
    pcfg = pretrain.PretrainConfig(batch=batch, seed=seed)
    dgrids = pretrain.device_grids(grids)
    label_check = pretrain.make_critic_check(cfg, (label_cfg or pcfg).replace(batch=batch, seed=seed))
    hit_checks = {k: pretrain.make_critic_check(cfg, hit_config(k).replace(batch=batch, seed=seed)) for k in HITS}
    out = {"critic": [], "label": [], **{k: [] for k in HITS}}
    for step in range(FRESH, FRESH + -(-samples // batch)):
        b = pretrain.batch_at(data, step, batch, seed)
        key = jax.random.fold_in(jax.random.key(seed), step)
        critic, label = label_check(params, b, key, dgrids)
        out["critic"].append(np.asarray(critic))
        out["label"].append(np.asarray(label))
        for k, check in hit_checks.items():
            out[k].append(-np.asarray(check(params, b, key, dgrids)[1]) > 0.5)
    return {k: np.concatenate(v)[:samples] for k, v in out.items()}


def hit_config(kind: str) -> pretrain.PretrainConfig:
    """A label that is -1 exactly on a hit of ``kind`` (HITS), 0 otherwise."""
    return pretrain.PretrainConfig(collision_radius=HITS[kind], clearance_weight=0.0, collision_penalty=1.0)


def candidates(params, cfg, data, grids, samples: int, batch: int, seed: int, g: int) -> dict:
    """The policy's own ``g`` candidates at ``samples`` dataset observations: their critic
    [N, G], the index NavDP follows [N] and their hits [N, G] of each kind."""
    dgrids = pretrain.device_grids(grids)

    @jax.jit
    def run(b, key):
        s = sampler.sample(params, cfg, pretrain._observation(b, cfg), sampler.draw_noise(key, cfg, batch, g))
        traj = pretrain.actions_to_trajectory(s.actions)
        hits = {k: pretrain.label_trajectories(hit_config(k), traj, b["pose"], b["scene"], dgrids) < -0.5 for k in HITS}
        return s.critic, s.best, hits

    out = {"critic": [], "best": [], **{k: [] for k in HITS}}
    for step in range(FRESH, FRESH + -(-samples // batch)):
        critic, best, hits = run(pretrain.batch_at(data, step, batch, seed), jax.random.fold_in(jax.random.key(seed + 1), step))
        out["critic"].append(np.asarray(critic))
        out["best"].append(np.asarray(best))
        for k in HITS:
            out[k].append(np.asarray(hits[k]))
    return {k: np.concatenate(v)[:samples] for k, v in out.items()}


def candidate_figures(c: dict) -> dict:
    """Hit rates of all candidates and of the one NavDP follows, and the mean AUC within the
    groups that hold both hits and clear candidates (how many: ``mixed_groups_*``)."""
    rows = np.arange(len(c["best"]))
    out = {"candidates": int(c["critic"].shape[1])}
    for k in HITS:
        mixed = [i for i in rows if 0 < c[k][i].sum() < c[k].shape[1]]
        out |= {f"cand_hit_rate_{k}": float(c[k].mean()), f"picked_hit_rate_{k}": float(c[k][rows, c["best"]].mean()),
                f"mixed_groups_{k}": len(mixed),
                f"cand_auc_{k}": float(np.mean([auc_low_flags(c["critic"][i], c[k][i]) for i in mixed])) if mixed
                else float("nan")}
    return out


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
    source = pretrained.resolve(args.policy) if args.policy else str(pretrained.path())
    with input_errors(f"cannot load policy {source}"):
        cfg, params = train._base_policy(source)
    with input_errors(f"cannot read expert data {args.data}"):
        data, grids = pretrain.load_dataset(args.data)
    label_cfg, label_from = training_label(source)
    result = {"policy": source, "data": args.data, "seed": args.seed, "label_from": label_from,
              **figures(pairs(params, cfg, data, grids, args.samples, args.batch, args.seed, label_cfg))}
    if args.candidates:
        result |= candidate_figures(candidates(params, cfg, data, grids, args.samples, args.batch, args.seed,
                                               args.candidates))
    if args.out:  # NaN (no hits of a kind) as null: valid JSON
        atomic_write_json(args.out, {k: None if isinstance(v, float) and np.isnan(v) else v for k, v in result.items()})
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
