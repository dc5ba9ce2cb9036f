"""How low a policy's critic goes on real observations, against the stop rule's threshold.

    python -m experiments.critic_range --scene cluttered-hard:0 --episodes 8 --ticks 60

Runs the episodes without the stop rule and prints the spread of the best and the worst
candidate's critic value per env and tick, and how often NavDP's rule (-3.0) would have fired.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys

import jax
import numpy as np
from tqdm.auto import tqdm

from jaxnav import evaluate, pretrained, train
from jaxnav.cli import input_errors


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", help="policy source (default: the shipped navdp_small)")
    ap.add_argument("--scene", default="cluttered-hard:0")
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--ticks", type=int, default=60)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--threshold", type=float, default=evaluate.EvalConfig.stop_threshold)
    return ap.parse_args(argv)


def critic_range(params, pcfg, scene: str, episodes: int, ticks: int, seed: int) -> dict:
    """Best and worst candidate critic [ticks, episodes], and the episodes' collision counts."""
    cfg = dataclasses.replace(evaluate.EvalConfig(), episodes_per_scene=episodes, pictures=0, stop_threshold=None,
                              max_episode_time=ticks * 0.1)
    _, scenes, eps, reset, step = evaluate._setup(pcfg, (scene,), cfg)
    k_reset, k_ticks = jax.random.split(jax.random.key(seed))
    states, best, worst = reset(jax.random.split(k_reset, episodes), scenes, eps), [], []
    for t in tqdm(range(ticks), desc="ticks", leave=False):
        noise = evaluate.draw_part_noise(jax.random.fold_in(k_ticks, t), pcfg, episodes, np.arange(episodes))
        states, s = step(params, states, noise)
        critic = np.asarray(s.critic)
        best.append(critic.max(1))
        worst.append(critic.min(1))
    return {"best": np.array(best), "worst": np.array(worst), "collisions": np.asarray(states.collisions)}


def main(argv=None) -> int:
    args = parse(argv)
    source = args.policy or str(pretrained.path())
    with input_errors(f"cannot load policy {source}"):
        pcfg, params = train._base_policy(source)
    with input_errors():
        r = critic_range(params, pcfg, args.scene, args.episodes, args.ticks, args.seed)
    best, worst = r["best"], r["worst"]
    print(f"{source} on {args.scene}: {args.episodes} episodes x {args.ticks} ticks, seed {args.seed}")
    print(f"best candidate's critic: min {best.min():.3f}, median {np.median(best):.3f}, max {best.max():.3f}")
    print(f"worst candidate's critic: min {worst.min():.3f}, median {np.median(worst):.3f}")
    print(f"env-ticks where the stop rule (best < {args.threshold}) fires: {(best < args.threshold).mean():.4f}")
    print(f"collisions per episode: {r['collisions'].tolist()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
