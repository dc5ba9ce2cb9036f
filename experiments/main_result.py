"""The main result (pretrained vs GRPO-FT5, seen/unseen, cluttered-hard and home, 3 seeds) as resumable jobs.

    python -m experiments.main_result run --max-minutes 9        # the next pending jobs, then stop
    python -m experiments.main_result run --max-minutes 6 --final-call   # ... the last call on this machine
    python -m experiments.main_result status                      # which jobs are done
    python -m experiments.main_result table --write               # the table into experiments/RESULTS.md
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

from jaxnav import main_result, sampler
from jaxnav.cli import input_errors

ROOT = Path(__file__).resolve().parent


def _positive(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be a positive number of groups, got {n}")
    return n


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("command", choices=["run", "status", "table"])
    ap.add_argument("--policy", help="pretrained policy source (default pretrained:navdp_small, the shipped one: "
                    "recorded by name, so runs carried to another machine still find it)")
    ap.add_argument("--results", default=str(ROOT / "results"), help="per-episode JSON (kept in the repo)")
    ap.add_argument("--runs", default=str(ROOT.parent / "runs" / "main"), help="GRPO run directories (checkpoints; not kept)")
    ap.add_argument("--max-minutes", type=float, help="run: start no job after this; a GRPO run stops at it (mid-iteration: snapshotted, resumed on the same machine)")
    ap.add_argument("--max-jobs", type=int, help="run: stop after completing this many jobs")
    ap.add_argument("--pretrained-only", action="store_true", help="run: the pretrained policy's evaluations "
                    "alone, skipping the GRPO runs and their evaluations")
    ap.add_argument("--final-call", action="store_true", help="run: no later call on this machine resumes "
                    "what this one leaves: a GRPO iteration starts only if it would end in time, and the time left "
                    "after the run stops goes to the pretrained evaluations; an evaluation starts if its fastest saved part "
                    "would end in time")
    ap.add_argument("--eval-precision", choices=sorted(sampler.PRECISIONS), help="the evaluations' sampler precision (default: the protocol's); parts "
                    "record it, so parts made with another are run again, never mixed")
    ap.add_argument("--micro-groups", type=_positive, help="run: groups per gradient-accumulation step of the GRPO "
                    "updates (default: the preset's); the same gradient up to rounding, so resumed runs take it "
                    "too, and each iteration logs the one it ran with")
    ap.add_argument("--write", action="store_true", help=f"table: write it into {ROOT / 'RESULTS.md'}")
    return ap.parse_args(argv)


def protocol_of(args) -> main_result.Protocol:
    """The protocol the command line names: the default one, with its policy, evaluation precision
    and update micro-batch overridden."""
    protocol = main_result.Protocol(policy=args.policy or "pretrained:navdp_small")
    if args.eval_precision:
        protocol = dataclasses.replace(protocol, eval_precision=args.eval_precision)
    if args.micro_groups is not None:
        protocol = dataclasses.replace(protocol, train_overrides={
            **protocol.train_overrides, "update__micro_groups": args.micro_groups})
    return protocol


def main(argv=None) -> int:
    args = parse(argv)
    with input_errors():
        _command(args)
    return 0


def _command(args) -> None:
    protocol = protocol_of(args)
    if args.command == "run":
        deadline = None if args.max_minutes is None else time.monotonic() + 60 * args.max_minutes
        finished = main_result.run_pending(protocol, args.results, args.runs, deadline, args.max_jobs,
                                           args.pretrained_only, args.final_call)
        print(f"{len(finished)} job(s) completed this call")
    if args.command in ("run", "status"):
        for job in main_result.jobs(protocol):
            print(f"[{'x' if main_result.done(protocol, job, args.results, args.runs) else ' '}] {job}")
        n, seconds, guessed = main_result.remaining_seconds(protocol, args.results, args.runs)
        print(f"{n} jobs to run: about {seconds / 3600:.1f} device-hours of calls by the logged times of the "
              f"finished ones ({guessed} estimated from another family; machine starts not counted)")
    if args.command == "table":
        text = main_result.table(protocol, args.results)
        print(text)
        if args.write:
            main_result.write_table(ROOT / "RESULTS.md", text)


if __name__ == "__main__":
    sys.exit(main())
