"""Collection throughput: each tick dispatched before the previous one's groups are stored, vs waiting;
or (``--compare-envs``) the same collection at several env counts.

    python -m benchmarks.collection --preset paper --policy pretrained:navdp_small   # the main result's collection (GPU)
    python -m benchmarks.collection --preset paper --policy pretrained:navdp_small --compare-envs 16,64 --episodes 64
    python -m benchmarks.collection --preset tiny --episodes 2 --repeats 1            # CPU smoke

Builds the preset's collector (its envs, window of scenes and buffer), compiles with one
collection, then times ``--repeats`` collections of ``--episodes`` episodes in each mode,
alternating (same key, so both modes run the same ticks and store the same groups). Throughput
is observation groups stored per second (B envs x stored ticks; each group G candidates
sampled, scored and one executed), the median over the repeats.

``--compare-envs`` builds one collector per env count (dispatching ahead), compiles each, then
alternates their collections; the first count is the baseline of the ratios. Envs that finish
their episodes while others still run tick on idle, and the groups/s counts that. The episodes
differ between env counts (each env draws its own), so only the throughput compares.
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


def time_env_counts(collectors: dict[int, Collector], params, scenes, capacity: int,
                    repeats: int) -> dict[int, list[dict]]:
    """Each env count's collection statistics (dispatching ahead), ``repeats`` times, alternating,
    after one compiling collection per count."""
    key = jax.random.key(0)
    with tempfile.TemporaryDirectory() as d:
        for n, collector in collectors.items():
            collector.collect(params, scenes, GroupBuffer(f"{d}/warm-{n}", capacity), key, desc=f"compile {n} envs")
        runs = {n: [] for n in collectors}
        for i in range(repeats):
            for n, collector in collectors.items():
                buffer = GroupBuffer(f"{d}/{i}-{n}", capacity)
                runs[n].append(collector.collect(params, scenes, buffer, key, desc=f"{n} envs"))
    return runs


def env_count_table(runs: dict[int, list[dict]]) -> list[str]:
    """Rows of the env-count comparison: medians over the repeats, and each count's groups/s as a
    ratio to the first count's."""
    rate = {n: statistics.median(r["groups_collected"] / r["collect_time_s"] for r in rs) for n, rs in runs.items()}
    base = next(iter(runs))
    versus = f"vs {base} envs" if base > 1 else "vs 1 env"
    lines = ["| envs | groups (first repeat) | ticks (first repeat) | collect s (median) | groups/s (median) | "
             f"{versus} |", "|---|---|---|---|---|---|"]
    for n, rs in runs.items():
        lines.append(f"| {n} | {rs[0]['groups_collected']} | {rs[0]['ticks']} | "
                     f"{statistics.median(r['collect_time_s'] for r in rs):.2f} | {rate[n]:.1f} | "
                     f"{rate[n] / rate[base]:.2f}x |")
    return lines


def env_counts(ap: argparse.ArgumentParser, text: str) -> list[int]:
    """``--compare-envs``'s comma list: at least two distinct counts, each at least 1."""
    try:
        counts = [int(x) for x in text.split(",")]
    except ValueError:
        ap.error(f"--compare-envs takes comma-separated env counts, got {text!r}")
    if len(counts) < 2 or len(set(counts)) != len(counts) or min(counts) < 1:
        ap.error(f"--compare-envs needs at least two distinct env counts, each at least 1, got {text!r}")
    return counts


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
    ap.add_argument("--compare-envs", help="comma-separated env counts to compare (dispatching ahead), "
                                           "the first the baseline, instead of the two modes")
    args = ap.parse_args(argv)
    counts = None if args.compare_envs is None else env_counts(ap, args.compare_envs)
    if counts and args.num_envs is not None:
        ap.error("--compare-envs and --num-envs exclude each other")
    if args.repeats < 1:
        ap.error(f"--repeats must be at least 1, got {args.repeats}")
    cfg = preset(ap, args)
    if args.episodes is not None:
        cfg = train.replace_nested(cfg, collect__episodes=args.episodes)
    pcfg, params, source = train.initial_policy(cfg, args.policy)
    scenes, capacity = cfg.scenes_for(0), cfg.grpo.capacity_episodes
    collector = lambda c: Collector(pcfg, c.collect, c.reward, c.grpo, pool=c.scene_pool)
    t0 = time.perf_counter()
    if counts:
        runs = time_env_counts({n: collector(train.replace_nested(cfg, collect__num_envs=n)) for n in counts},
                               params, scenes, capacity, args.repeats)
    else:
        runs = time_modes(collector(cfg), params, scenes, capacity, args.repeats)
    total = time.perf_counter() - t0
    c = cfg.collect
    envs = f"env counts {', '.join(map(str, counts))} (dispatching ahead)" if counts else f"{c.num_envs} envs"
    lines = [f"### Collection, preset `{args.preset}`, policy `{source}` on {jax.devices()[0].device_kind} "
             f"({time.strftime('%Y-%m-%d')})", "",
             f"{c.episodes} episodes per collection over scenes {', '.join(scenes)}; {envs}; "
             f"precision {c.precision}, G = {pcfg.num_samples}; median of {args.repeats} collections per "
             f"{'env count' if counts else 'mode'}, alternating, after one compiling collection each "
             f"(whole run {total:.0f} s).", ""]
    lines += env_count_table(runs) if counts else mode_table(runs)
    report(lines, args.write)


def mode_table(runs: dict[str, list[dict]]) -> list[str]:
    """Rows of the two modes (medians over the repeats) and the ratio line."""
    rate = {m: statistics.median(r["groups_collected"] / r["collect_time_s"] for r in rs) for m, rs in runs.items()}
    lines = ["| mode | groups | ticks | collect s (median) | groups/s (median) |", "|---|---|---|---|---|"]
    for mode, rs in runs.items():
        lines.append(f"| {mode} | {rs[0]['groups_collected']} | {rs[0]['ticks']} | "
                     f"{statistics.median(r['collect_time_s'] for r in rs):.2f} | {rate[mode]:.1f} |")
    base, fast = rate["waits for storing"], rate["dispatches ahead"]
    return lines + ["", f"Dispatching ahead: {fast / base:.2f}x the groups/s of waiting, same run."]

if __name__ == "__main__":
    main()
