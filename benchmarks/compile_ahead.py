"""A cold GRPO iteration with the update compiled during the collection, against after it.

Each run is a fresh process with no compilation cache, so both of its collection tick and update
compile; it trains one iteration and reports its record. Runs alternate between the two modes
(``compile_ahead`` on: `train.Trainer._compile_update_meanwhile`; off: the update compiles when it
first runs), and the table gives each mode's median and the ratio of their iteration times.

    python -m benchmarks.compile_ahead --preset paper --policy pretrained:navdp_small --episodes 16   # GPU
    python -m benchmarks.compile_ahead --preset tiny --episodes 1 --repeats 1   # CPU smoke
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

KEYS = ("iteration_s", "collect_time_s", "update_time_s", "update_compile_s")
MODES = ("after", "during")  # the baseline first


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--policy", help="policy source (checkpoint, run dir, pretrained:NAME, random:PRESET:SEED)")
    ap.add_argument("--episodes", type=int, help="episodes collected (default: the preset's)")
    ap.add_argument("--num-envs", type=int)
    ap.add_argument("--repeats", type=int, default=2, help="runs of each mode")
    ap.add_argument("--child", choices=MODES, help=argparse.SUPPRESS)
    ap.add_argument("--write", action="store_true", help="append the table to benchmarks/RESULTS.md")
    return ap


def child(args) -> dict:
    """One cold iteration in this process; its record's times."""
    import jax
    jax.config.update("jax_enable_compilation_cache", False)
    from jaxnav import train
    overrides = {k: v for k, v in {"collect__episodes": args.episodes, "collect__num_envs": args.num_envs}.items()
                 if v is not None}
    cfg = train.replace_nested(train.TRAIN_PRESETS[args.preset](), iterations=1, **overrides)
    with tempfile.TemporaryDirectory() as run_dir:
        (record,) = train.train(cfg, run_dir, policy=args.policy, compile_ahead=args.child == "during")
    return {k: float(record.get(k, 0.0)) for k in KEYS} | {"device": jax.devices()[0].device_kind}


def run_child(argv: list[str], mode: str) -> dict:
    """The record of one child process (its last stdout line)."""
    env = {k: v for k, v in os.environ.items() if k != "JAX_COMPILATION_CACHE_DIR"}
    proc = subprocess.run([sys.executable, "-m", "benchmarks.compile_ahead", *argv, "--child", mode],
                          capture_output=True, text=True, env=env)
    if proc.returncode:
        raise SystemExit(f"error: the {mode} run failed (status {proc.returncode}): {proc.stderr.strip()[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def table(args, runs: dict[str, list[dict]]) -> list[str]:
    """Markdown: each mode's median times and the iteration-time ratio (after / during)."""
    med = {m: {k: float(np.median([r[k] for r in rs])) for k in KEYS} for m, rs in runs.items()}
    device = runs[MODES[0]][0]["device"]
    lines = [f"### Cold GRPO iteration, update compiled after vs during the collection, preset `{args.preset}`, "
             f"policy `{args.policy or 'random'}` on {device} ({time.strftime('%Y-%m-%d')})", "",
             f"{args.repeats} fresh processes per mode, alternating, no compilation cache; medians.", "",
             "| update compiled | iteration s | collect s | update s | compiled meanwhile s |", "|---|---|---|---|---|"]
    lines += [f"| {m} the collection | " + " | ".join(f"{med[m][k]:.1f}" for k in KEYS) + " |" for m in MODES]
    ratio = med["after"]["iteration_s"] / med["during"]["iteration_s"]
    lines += ["", f"Iteration time, after / during: **{ratio:.2f}x**."]
    return lines


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser().parse_args(argv)
    if args.child:
        print(json.dumps(child(args)))
        return
    if args.repeats < 1:
        raise SystemExit("error: --repeats must be at least 1")
    runs = {m: [] for m in MODES}
    for i in range(args.repeats):
        for mode in MODES:
            runs[mode].append(run_child(argv, mode))
            print(f"run {i + 1} {mode}: {runs[mode][-1]}", flush=True)
    from benchmarks.sampling import report
    report(table(args, runs), args.write)


if __name__ == "__main__":
    main()
