"""Collection throughput: each tick dispatched before the previous one's groups are stored, vs waiting.

    python -m benchmarks.collection --preset paper --policy pretrained:navdp_small   # the main result's collection (GPU)
    python -m benchmarks.collection --preset tiny --episodes 2 --repeats 1            # CPU smoke

Builds the preset's collector (its envs, window of scenes and buffer), compiles with one
collection, then times ``--repeats`` collections of ``--episodes`` episodes in each mode,
alternating (same key, so both modes run the same ticks and store the same groups). Throughput
is observation groups stored per second (B envs x stored ticks; each group G candidates
sampled, scored and one executed), the median over the repeats.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import jax

from benchmarks.sampling import report
from jaxnav import train
from jaxnav.buffer import GroupBuffer
from jaxnav.collect import Collector

MODES = {"waits for storing": False, "dispatches ahead": True}


def time_modes(collector: Collector, params, scenes, capacity: int, repeats: int) -> dict[str, list[dict]]:
    """Each mode's collection statistics, ``repeats`` times, after one compiling collection."""
    key = jax.random.key(0)
    with tempfile.TemporaryDirectory() as d:
        collector.collect(params, scenes, GroupBuffer(f"{d}/warm", capacity), key, desc="compile")
        runs = {mode: [] for mode in MODES}
        for i in range(repeats):
            for mode, overlap in MODES.items():
                buffer = GroupBuffer(f"{d}/{i}-{overlap}", capacity)
                runs[mode].append(collector.collect(params, scenes, buffer, key, desc=mode, overlap=overlap))
    return runs


def parser(doc: str) -> argparse.ArgumentParser:
    """A collection benchmark's CLI: ``--preset``, ``--policy``, ``--num-envs`` and ``--write``."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--preset", choices=sorted(train.TRAIN_PRESETS), default="tiny")
    ap.add_argument("--policy", help="policy source (checkpoint, run dir, random:PRESET:SEED, pretrained:NAME); "
                                     "default: the preset's policy with random weights")
    ap.add_argument("--num-envs", type=int, help="envs collected in parallel (default: the preset's)")
    ap.add_argument("--write", action="store_true", help="append the table to benchmarks/RESULTS.md")
    return ap


def preset(ap: argparse.ArgumentParser, args) -> train.TrainConfig:
    """The preset named by ``args``, with ``--num-envs`` if given."""
    cfg = train.TRAIN_PRESETS[args.preset]()
    if args.num_envs is not None:
        if args.num_envs < 1:
            ap.error(f"--num-envs must be at least 1, got {args.num_envs}")
        cfg = train.replace_nested(cfg, collect__num_envs=args.num_envs)
    return cfg


def main(argv=None):
    ap = parser(__doc__)
    ap.add_argument("--episodes", type=int, help="episodes per collection (default: the preset's)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    cfg = preset(ap, args)
    if args.episodes is not None:
        cfg = train.replace_nested(cfg, collect__episodes=args.episodes)
    pcfg, params, source = train.initial_policy(cfg, args.policy)
    collector = Collector(pcfg, cfg.collect, cfg.reward, cfg.grpo, pool=cfg.scene_pool)
    t0 = time.perf_counter()
    runs = time_modes(collector, params, cfg.scenes_for(0), cfg.grpo.capacity_episodes, args.repeats)
    total = time.perf_counter() - t0
    rate = {m: statistics.median(r["groups_collected"] / r["collect_time_s"] for r in rs) for m, rs in runs.items()}
    base, fast = rate["waits for storing"], rate["dispatches ahead"]
    c = cfg.collect
    lines = [f"### Collection, preset `{args.preset}`, policy `{source}` on {jax.devices()[0].device_kind} "
             f"({time.strftime('%Y-%m-%d')})", "",
             f"{c.episodes} episodes per collection over scenes {', '.join(cfg.scenes_for(0))}, {c.num_envs} envs, "
             f"precision {c.precision}, G = {pcfg.num_samples}; median of {args.repeats} collections per mode, "
             f"alternating, after one compiling collection (whole run {total:.0f} s).", "",
             "| mode | groups | ticks | collect s (median) | groups/s (median) |", "|---|---|---|---|---|"]
    for mode, rs in runs.items():
        lines.append(f"| {mode} | {rs[0]['groups_collected']} | {rs[0]['ticks']} | "
                     f"{statistics.median(r['collect_time_s'] for r in rs):.2f} | {rate[mode]:.1f} |")
    lines += ["", f"Dispatching ahead: {fast / base:.2f}x the groups/s of waiting, same run."]
    report(lines, args.write)


if __name__ == "__main__":
    main()
