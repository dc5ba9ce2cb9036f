"""The paper's main result at our scale (issue 5) as resumable jobs.

Pretrained vs GRPO-FT5 on the seen (training pool) and unseen (held-out) splits of the
``cluttered-hard`` and ``home`` families, three seeds. The jobs run in a fixed order: per
(family, seed) the pretrained evaluations, the GRPO run and its evaluations. An
evaluation is done once its ``summary.json`` exists (written after ``episodes.json``) and
records the protocol's settings (and, pretrained, the policy's digest), a
GRPO run once its last iteration is in ``metrics.jsonl``, both its evaluations are done, or it has diverged (recorded with the
results, ``grpo-ft5/FAMILY/diverged-seedS.json``: it ends there and its best checkpoint, else
its starting policy, is what gets evaluated); a
killed job is redone (evaluation) or resumed (training), so the protocol spans as many
time-limited device calls as it needs. `table` recomputes every figure from the per-episode
JSON and names the diverged runs.
"""
from __future__ import annotations

import dataclasses
import functools
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import jax
import numpy as np
from scipy import stats

from jaxnav import evaluate, train
from jaxnav.collect import summarize
from jaxnav.fileio import atomic_write_json, atomic_write_text, directory_lock
from jaxnav.runlog import Checkpoints, policy_digest

SEEDS = (1234, 42, 10)
FAMILIES = {"cluttered-hard": ("paper", ("seen", "unseen")), "home": ("paper-home", ("home-seen", "home-unseen"))}
POLICIES = ("pretrained", "grpo-ft5")
EPISODE_METRICS = {  # the table's metrics: each a mean over episodes of this per-episode value
    "success_rate": lambda r: r["success"], "spl": lambda r: r["spl"], "collisions_per_episode": lambda r: r["collisions"],
    "collision_episode_fraction": lambda r: float(r["collisions"] > 0)}
METRICS = tuple(EPISODE_METRICS)
TABLE_BEGIN, TABLE_END = "<!-- main-result table: begin -->", "<!-- main-result table: end -->"


@dataclass(frozen=True)
class Protocol:
    policy: str  # the pretrained policy: ``pretrained:NAME``, converted dir, checkpoint or ``random:PRESET:SEED``
    families: dict = field(default_factory=lambda: dict(FAMILIES))  # family -> (train preset, split names)
    seeds: tuple[int, ...] = SEEDS
    split_specs: dict = field(default_factory=lambda: dict(evaluate.SPLITS))  # split -> scene specs
    episodes: dict = field(default_factory=lambda: dict(evaluate.SPLIT_EPISODES))  # split -> episodes per scene
    max_episode_time: float = 120.0
    eval_precision: str = "bf16"  # the sampler's in evaluations (both policies alike); see experiments/RESULTS.md
    eval_chunk_envs: int = 126  # envs per saved part of an evaluation: one fits a short device lease
    train_overrides: dict = field(default_factory=dict)  # `train.replace_nested` overrides of every preset

    def train_config(self, family: str, seed: int) -> train.TrainConfig:
        preset = train.TRAIN_PRESETS[self.families[family][0]]()
        return train.replace_nested(preset, **{"seed": seed, **self.train_overrides})

    def eval_config(self, split: str) -> evaluate.EvalConfig:
        return dataclasses.replace(evaluate.EvalConfig(), episodes_per_scene=self.episodes[split],
                                   max_episode_time=self.max_episode_time, pictures=0,
                                   precision=self.eval_precision, chunk_envs=self.eval_chunk_envs)


@dataclass(frozen=True)
class Job:
    kind: str  # "eval" or "train"
    family: str
    seed: int
    policy: str = "pretrained"  # evaluations: one of POLICIES
    split: str = ""

    def __str__(self) -> str:
        if self.kind == "train":
            return f"train GRPO-FT5 {self.family} seed {self.seed}"
        return f"evaluate {self.policy} on {self.family}/{self.split} seed {self.seed}"


def jobs(p: Protocol) -> list[Job]:
    """Every job of the protocol, in the order they run: per family and seed, the pretrained
    evaluations, the GRPO run and its evaluations (so that paired seeds complete early)."""
    out = []
    for f, (_, splits) in p.families.items():
        for s in p.seeds:
            out += [Job("eval", f, s, "pretrained", split) for split in splits]
            out += [Job("train", f, s)] + [Job("eval", f, s, "grpo-ft5", split) for split in splits]
    return out


def run_dir(runs: Path, family: str, seed: int) -> Path:
    return Path(runs) / f"{family}-{seed}"


def eval_dir(results: Path, job: Job) -> Path:
    return Path(results) / job.policy / job.family / job.split / f"seed{job.seed}"


def _json_lines(path: Path) -> list[dict]:
    """The complete JSON lines of ``path`` (a line cut short by a killed write is skipped)."""
    out = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def diverged_path(results: Path, family: str, seed: int) -> Path:
    """Where a diverged GRPO run is recorded: beside its evaluations (kept with the results)."""
    return Path(results) / "grpo-ft5" / family / f"diverged-seed{seed}.json"


def diverged(results: Path, family: str, seed: int) -> dict | None:
    """What a diverged GRPO run recorded (None if it has not diverged)."""
    path = diverged_path(results, family, seed)
    return json.loads(path.read_text()) if path.exists() else None


@functools.lru_cache(maxsize=4)
def _digest(source: str) -> str:
    return policy_digest(train._base_policy(source)[1])


def stale(p: Protocol, job: Job, results: Path) -> str | None:
    """Why an evaluation's results on disk do not count (None when they do): missing, or made
    with other settings or (pretrained) another policy than the protocol's."""
    path = eval_dir(results, job) / "summary.json"
    if not path.exists():
        return "not run"
    summary = json.loads(path.read_text())
    want = evaluate.settings(p.split_specs[job.split], [job.seed], p.eval_config(job.split))
    differ = [k for k, v in want.items() if summary.get(k) != v]
    if differ:
        return f"made with other settings ({', '.join(differ)})"
    if job.policy == "pretrained" and summary.get("policy_digest") != _digest(p.policy):
        return f"made with another policy than {p.policy!r}"
    return None


def done(p: Protocol, job: Job, results: Path, runs: Path) -> bool:
    """An evaluation: its results count (`stale`). A GRPO run: its last iteration is logged, it
    has diverged, or both its evaluations are done (its run directory is not kept)."""
    if job.kind == "eval":
        return stale(p, job, results) is None
    if diverged(results, job.family, job.seed) is not None:
        return True
    if all(stale(p, e, results) is None for e in jobs(p)
           if e.kind == "eval" and e.policy == "grpo-ft5" and (e.family, e.seed) == (job.family, job.seed)):
        return True
    last = p.train_config(job.family, job.seed).iterations - 1
    return any(r.get("iteration") == last for r in _json_lines(run_dir(runs, job.family, job.seed) / "metrics.jsonl"))


def _train(p: Protocol, job: Job, rdir: Path, results: Path, deadline: float | None, whole_iterations: bool) -> None:
    """Runs or resumes the GRPO run; a divergence is recorded (the protocol goes on) instead of raised.
    With ``whole_iterations``, an iteration of a run that logged none is taken to need `iteration_estimate`."""
    guess = iteration_estimate(p, _json_lines(results / "jobs.jsonl")) if whole_iterations else 0.0
    try:
        train.train(p.train_config(job.family, job.seed), rdir, policy=p.policy, resume=True, deadline=deadline,
                    whole_iterations=whole_iterations, unlogged_iteration_s=guess)
    except train.TrainingDiverged as e:
        iterations = [r["iteration"] for r in _json_lines(rdir / "metrics.jsonl") if "iteration" in r]
        ckpt = Checkpoints(rdir, create=False)
        try:
            has_best = ckpt.best_step() is not None
        finally:
            ckpt.close()
        path = diverged_path(results, job.family, job.seed)
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_json(path, {"error": str(e), "iterations_done": len(iterations), "has_best": has_best})
        print(f"-- {job} diverged: {e}", flush=True)


def _fine_tuned_source(p: Protocol, job: Job, results: Path, rdir: Path) -> str:
    """The run's best checkpoint; a run that diverged before saving one leaves its starting policy."""
    info = diverged(results, job.family, job.seed)
    return p.policy if info is not None and not info["has_best"] else str(rdir)


def run_job(p: Protocol, job: Job, results: Path, runs: Path, deadline: float | None = None,
            whole_iterations: bool = False) -> None:
    rdir = run_dir(runs, job.family, job.seed)
    if job.kind == "train":
        _train(p, job, rdir, Path(results), deadline, whole_iterations)
        return
    source = p.policy if job.policy == "pretrained" else _fine_tuned_source(p, job, Path(results), rdir)
    pcfg, params = train._base_policy(source)
    evaluate.evaluate(params, pcfg, p.split_specs[job.split], [job.seed], p.eval_config(job.split),
                      eval_dir(results, job), deadline)


def eval_estimate(log: list[dict], job: Job) -> float:
    """Seconds the next part of an evaluation is expected to take: 1.1 x the slowest part of the
    latest logged evaluation of its family and split (else of any; a record without parts counts
    when done, as one part), so that a change of the code's speed shows at once; 0 with none logged.
    The slowest, as a call's first part compiles its programs unless a carried cache holds them
    (within an evaluation, later parts start by the latest part's time: `evaluate.evaluate`)."""
    evals = [r for r in log if r["kind"] == "eval" and (r["done"] or r.get("slowest_part"))]
    same = [r for r in evals if (r.get("family"), r.get("split")) == (job.family, job.split)]
    latest = (same or evals)[-1:]
    return 1.1 * latest[0].get("slowest_part", latest[0]["seconds"]) if latest else 0.0


def iteration_estimate(p: Protocol, log: list[dict]) -> float:
    """Seconds a GRPO iteration is taken to need before its run has logged one: 1.1 x the mean,
    over the finished runs in the jobs log, of their calls' seconds summed per iteration (their
    compiles and the work a deadline cut off included); 0 with none finished."""
    spent, finished = {}, {}
    for r in log:
        if r["kind"] == "train":
            spent[r["job"]] = spent.get(r["job"], 0.0) + r["seconds"]
            if r["done"]:
                finished[r["job"]] = p.train_config(r["family"], r["seed"]).iterations
    return 1.1 * float(np.mean([spent[j] / n for j, n in finished.items()])) if finished else 0.0


def fastest_part(results: Path, job: Job, device: str | None = None) -> float:
    """1.1 x the fastest saved part (run on ``device``, a device kind, if given) of the evaluations of
    ``job``'s family and split, else of any: what a part takes once its programs are compiled or
    cached (an optimistic guess for a call's first part, which may compile); 0 with none saved."""
    for pattern in (f"*/{job.family}/{job.split}/seed*", "*/*/*/seed*"):
        parts = [s for d in sorted(Path(results).glob(pattern)) for s in evaluate.part_seconds(d, device)]
        if parts:
            return 1.1 * min(parts)
    return 0.0


def remaining_seconds(p: Protocol, results, runs) -> tuple[int, float, int]:
    """(jobs not done, the device-seconds they should take, how many of them have no finished job
    of their kind, family and split to go by). A pending job should last as long as the finished
    ones of its kind, family and split did on average (their logged calls summed), else those of
    its kind in any family, less what it has logged already; a kind with none finished counts 0."""
    spent = {}
    for r in _json_lines(Path(results) / "jobs.jsonl"):
        spent[r["job"]] = spent.get(r["job"], 0.0) + r["seconds"]
    pending = [j for j in jobs(p) if not done(p, j, Path(results), Path(runs))]
    finished = [j for j in jobs(p) if j not in pending and str(j) in spent]
    total, guessed = 0.0, 0
    for job in pending:
        like = [spent[str(j)] for j in finished if (j.kind, j.family, j.split) == (job.kind, job.family, job.split)]
        if not like:
            guessed += 1
            like = [spent[str(j)] for j in finished if j.kind == job.kind] or [0.0]
        total += max(0.0, float(np.mean(like)) - spent.get(str(job), 0.0))
    return len(pending), total, guessed


def run_pending(p: Protocol, results, runs, deadline: float | None = None,
                max_jobs: int | None = None, pretrained_only: bool = False, final_call: bool = False) -> list[Job]:
    """Runs the jobs not done yet, in order, until ``deadline`` (``time.monotonic()``) or
    ``max_jobs`` have completed; returns the jobs completed. ``pretrained_only`` runs the
    pretrained policy's evaluations alone (no GRPO run, so they need no long call). An evaluation runs in saved parts
    (`evaluate.evaluate`): it starts, or goes on, only while its next part's estimate
    (`eval_estimate`, from ``results/jobs.jsonl``) would end in time; a GRPO run stops at the deadline (mid-iteration:
    `train.Trainer.run`) and ends the call when it does (its evaluations need it). ``final_call``
    (no later call on this machine resumes what it leaves): a GRPO iteration starts only if it
    would end in time (by its run's log, else `iteration_estimate`), and once the run stops short the rest of the call goes to the pretrained
    evaluations, which need no run; and every evaluation starts if its fastest saved part on this
    card kind (`fastest_part`) would end in time, as no later call on the machine would use the
    time (a part runs to its end: the call's own timeout, e.g. `j5_main.sh`'s, is what cuts one off). ``results`` is locked meanwhile, so a second call there is
    refused (`DirectoryBusy`)."""
    with directory_lock(results, "main-result run"):
        return _run_pending(p, Path(results), Path(runs), deadline, max_jobs, pretrained_only, final_call)


def _run_pending(p: Protocol, results: Path, runs: Path, deadline: float | None, max_jobs: int | None,
                 pretrained_only: bool, final_call: bool) -> list[Job]:
    log = results / "jobs.jsonl"
    completed = []
    for job in jobs(p):
        if (pretrained_only and (job.kind, job.policy) != ("eval", "pretrained")) or done(p, job, results, runs):
            continue
        if max_jobs is not None and len(completed) >= max_jobs:
            break
        need = 0.0
        if job.kind == "eval":  # a final call's leftover has no later use: a part the call's timeout cuts off costs only its time
            need = (fastest_part(results, job, jax.devices()[0].device_kind) if final_call
                    else eval_estimate(_json_lines(log), job))
        if deadline is not None and time.monotonic() + need > deadline:
            print(f"-- stopping before: {job} (too little time left)", flush=True)
            break
        why = stale(p, job, results) if job.kind == "eval" else "not run"
        print(f"-- {job}" + ("" if why == "not run" else f" (again: the results there were {why})"), flush=True)
        t0 = time.monotonic()
        run_job(p, job, results, runs, deadline, whole_iterations=final_call)
        record = {"job": str(job), **dataclasses.asdict(job), "seconds": round(time.monotonic() - t0, 1),
                  "done": done(p, job, results, runs)}
        parts = evaluate.part_seconds(eval_dir(results, job)) if job.kind == "eval" else []
        log.parent.mkdir(parents=True, exist_ok=True)
        with log.open("a") as f:
            f.write(json.dumps({**record, **({"slowest_part": max(parts)} if parts else {})}) + "\n")
        if not done(p, job, results, runs):
            if not (final_call and job.kind == "train"):
                break
            pretrained_only = True  # the run's evaluations wait for it; the pretrained ones do not
            continue
        completed.append(job)
    return completed


def seed_means(p: Protocol, results, policy: str, family: str, split: str, seed: int) -> dict | None:
    """SR, SPL, collisions of one evaluation from its per-episode records, with the device and
    seconds it ran (None if not run or its results do not count: `stale`)."""
    job = Job("eval", family, seed, policy, split)
    if stale(p, job, Path(results)) is not None:
        return None
    path = eval_dir(Path(results), job)
    summary = json.loads((path / "summary.json").read_text())
    records = json.loads((path / "episodes.json").read_text())
    return {**summarize(records), "records": records, "device": summary["device"], "seconds": summary["seconds"]}


def _episode_key(r: dict) -> tuple:
    return r["scene"].partition("?")[0], r["episode"], r["seed"]  # the scene's name, not where its file lay


def t_interval(d) -> dict:
    """``mean`` of the differences ``d`` with its 95 % t-interval ``low``, ``high`` (NaN for fewer than 2)."""
    d = np.asarray(d, dtype=float)
    half = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else np.nan
    return {"mean": float(d.mean()), "low": float(d.mean() - half), "high": float(d.mean() + half)}


def paired_difference(fine_tuned: list[dict], pretrained: list[dict]) -> dict:
    """Fine-tuned minus pretrained over the same episodes (scene, episode index, seed: one start
    and goal): per metric of `METRICS` the mean per-episode difference with its 95 % t-interval
    (`t_interval`); and McNemar's exact two-sided p for success (``success_p``), from the episodes
    only one policy succeeded in (``wins``: the fine-tuned one, ``losses``)."""
    a, b = ({_episode_key(r): r for r in rs} for rs in (fine_tuned, pretrained))
    if not a or len(a) != len(fine_tuned) or len(b) != len(pretrained):
        raise ValueError(f"no episodes, or one episode twice: {len(fine_tuned)} fine-tuned records of {len(a)} "
                         f"episodes, {len(pretrained)} pretrained records of {len(b)}")
    if a.keys() != b.keys():
        raise ValueError(f"the two evaluations ran other episodes: {len(a.keys() - b.keys())} only fine-tuned, "
                         f"{len(b.keys() - a.keys())} only pretrained")
    keys = sorted(a)
    out = {m: t_interval([value(a[k]) - value(b[k]) for k in keys]) for m, value in EPISODE_METRICS.items()}
    wins = sum(a[k]["success"] > b[k]["success"] for k in keys)
    losses = sum(a[k]["success"] < b[k]["success"] for k in keys)
    p = stats.binomtest(wins, wins + losses, 0.5).pvalue if wins + losses else 1.0
    return {**out, "wins": int(wins), "losses": int(losses), "success_p": float(p), "episodes": len(keys)}


def scene_rows(label: str, fine_tuned: list[dict], pretrained: list[dict]) -> list[str]:
    """Markdown rows of the per-scene table: per scene (by name) both policies' SR and the paired
    differences (`paired_difference`) over that scene's episodes, pooled over the seeds given."""
    scene = lambda r: _episode_key(r)[0]
    rows = []
    for name in sorted({scene(r) for r in pretrained}):
        a, b = ([r for r in rs if scene(r) == name] for rs in (fine_tuned, pretrained))
        d = paired_difference(a, b)
        rows.append(f"| {label} | {name} | {d['episodes']} | {np.mean([r['success'] for r in b]):.3f} | "
                    f"{np.mean([r['success'] for r in a]):.3f} | {_ci(d['success_rate'], 100, '+.1f')} | "
                    f"{_ci(d['spl'], 100, '+.1f')} | {_ci(d['collisions_per_episode'], 1, '+.2f')} |")
    return rows


def outcome_row(label: str, policy: str, seeds: list[int], records: list[dict], max_time: float) -> str:
    """A Markdown row of how episodes ended: of the failures, the fraction that ended before the
    ``max_time`` timeout (stuck, in practice), the fraction with a contact and their median count of
    collisions; of the successes, the fraction with a contact and its median among them."""
    fail, succ = ([r for r in records if bool(r["success"]) is ok] for ok in (False, True))
    frac = lambda rs, f: f"{np.mean([f(r) for r in rs]):.3f}" if rs else "-"
    median = lambda rs: f"{np.median([r['collisions'] for r in rs]):.1f}" if rs else "-"
    hit = lambda r: r["collisions"] > 0
    return (f"| {label} | {policy} | {', '.join(map(str, seeds))} | {len(fail)} | {frac(fail, lambda r: r['time'] < max_time - 1e-6)} | "
            f"{frac(fail, hit)} | {median(fail)} | {len(succ)} | {frac(succ, hit)} | "
            f"{median([r for r in succ if hit(r)])} |")


def _ci(d: dict, scale: float, fmt: str) -> str:
    """``mean (95 % CI low to high)`` of a `t_interval`, scaled; ``n/a`` for the bounds of one value."""
    bounds = ("n/a" if np.isnan(d["low"]) else f"{scale * d['low']:{fmt}} to {scale * d['high']:{fmt}}")
    return f"{scale * d['mean']:{fmt}} (95 % CI {bounds})"


def gain_line(label: str, d: dict, by_seed: dict) -> str:
    """One line of the table's GRPO-FT5 minus pretrained list: `paired_difference` ``d`` over the
    pooled episodes and, given two or more seeds, the interval over the seeds' SR and SPL
    differences ``by_seed`` (metric -> one difference per seed), which includes the spread between
    training runs that the episode interval leaves out."""
    p = f"= {d['success_p']:.3f}" if d["success_p"] >= 1e-3 else "< 0.001"
    seeds = len(by_seed["success_rate"])
    line = (f"- {label} ({seeds} paired seed{'s' * (seeds != 1)}, {d['episodes']} paired episodes): "
            f"SR {_ci(d['success_rate'], 100, '+.1f')} points, McNemar p {p} ({d['wins']} episodes only GRPO-FT5 "
            f"succeeded in, {d['losses']} only pretrained); SPL {_ci(d['spl'], 100, '+.1f')} points; collisions / "
            f"episode {_ci(d['collisions_per_episode'], 1, '+.2f')}; episodes with a collision "
            f"{_ci(d['collision_episode_fraction'], 100, '+.1f')} points")
    if seeds > 1:
        line += (f"; over the seeds' differences: SR {_ci(t_interval(by_seed['success_rate']), 100, '+.1f')} points, "
                 f"SPL {_ci(t_interval(by_seed['spl']), 100, '+.1f')} points")
    return line


def mean_std(values) -> str:
    """``mean +- sample std`` (ddof 1) of one metric over seeds; ``+- -`` for a single seed."""
    spread = f"{np.std(values, ddof=1):.3f}" if len(values) > 1 else "-"
    return f"{np.mean(values):.3f} +- {spread}"


def table(p: Protocol, results) -> str:
    """Markdown: mean +- sample std over the seeds run, per family, split and policy; gains of GRPO-FT5;
    the GRPO runs that diverged."""
    lines = ["| family | split | policy | seeds | episodes / seed | SR | SPL | collisions / episode | episodes with a collision | device, minutes / seed |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    gains, scenes, outcomes = [], [], []
    for family, (_, splits) in p.families.items():
        for split in splits:
            by_seed = {}
            for policy in POLICIES:
                by_seed[policy] = {s: m for s in p.seeds
                                   if (m := seed_means(p, results, policy, family, split, s)) is not None}
                evals = list(by_seed[policy].values())
                if not evals:
                    lines.append(f"| {family} | {split} | {policy} | 0 | - | not run | | | | |")
                    continue
                cells = [mean_std([r[m] for r in evals]) for m in METRICS]
                cells.append(", ".join(sorted({r["device"] for r in evals})) + ", "
                             + " / ".join(f"{r['seconds'] / 60:.1f}" for r in evals))
                lines.append(f"| {family} | {split} | {policy} | {len(evals)} | {evals[0]['episodes']} | " + " | ".join(cells) + " |")
            paired = [s for s in p.seeds if s in by_seed["pretrained"] and s in by_seed["grpo-ft5"]]
            for policy in POLICIES:  # over the paired seeds if any, so that the two rows compare
                seeds = paired or sorted(by_seed[policy])
                if seeds:
                    outcomes.append(outcome_row(f"{family} / {split}", policy, seeds,
                                                [r for s in seeds for r in by_seed[policy][s]["records"]],
                                                p.max_episode_time))
            if paired:
                pooled = [[r for s in paired for r in by_seed[policy][s]["records"]] for policy in ("grpo-ft5", "pretrained")]
                per_seed = {m: [by_seed["grpo-ft5"][s][m] - by_seed["pretrained"][s][m] for s in paired] for m in METRICS}
                gains.append(gain_line(f"{family} / {split}", paired_difference(*pooled), per_seed))
                scenes += scene_rows(f"{family} / {split}", *pooled)
    notes = [f"- {f} seed {s}: diverged after {d['iterations_done']} iterations "
             f"({'its best checkpoint' if d['has_best'] else 'no checkpoint: the pretrained policy'} evaluated as "
             f"grpo-ft5): {d['error']}" for f in p.families for s in p.seeds
             if (d := diverged(results, f, s)) is not None]
    lines += [""] + ["GRPO-FT5 minus pretrained over the episodes both ran, pooled over the seeds both were run "
                      "with (the episode intervals leave out the spread between training runs and treat a scene's "
                      "episodes as independent; with two or more seeds the interval over the seeds' differences "
                      "follows):"] + gains if gains else []
    lines += ["", "Per scene, the same pairing (a scene's episodes pooled over the paired seeds; differences "
                  "GRPO-FT5 minus pretrained):", "",
              "| family / split | scene | paired episodes | SR pretrained | SR GRPO-FT5 | SR difference, points | "
              "SPL difference, points | collisions / episode difference |", "|---|---|---|---|---|---|---|---|"
              ] + scenes if scenes else []
    lines += ["", "How episodes ended, over the paired seeds (else every seed run). A failure that ended before "
                  "the timeout was stuck (moved under 0.3 m in 15 s) or, rarely, invalid (`mjx_envs.task`):", "",
              "| family / split | policy | seeds | failures | of them ended before the timeout | of them with a collision | "
              "median collisions of a failure | successes | of them with a collision | median collisions of a "
              "success with any |", "|---|---|---|---|---|---|---|---|---|---|"] + outcomes if outcomes else []
    lines += [""] + ["GRPO runs that diverged:"] + notes if notes else []
    return "\n".join(lines) + "\n"


def write_table(path, text: str) -> None:
    """Puts ``text`` between the table markers of ``path`` (appended with markers if absent)."""
    path = Path(path)
    doc = path.read_text() if path.exists() else ""
    block = f"{TABLE_BEGIN}\n{text}{TABLE_END}"
    if TABLE_BEGIN in doc and TABLE_END in doc:
        head, _, rest = doc.partition(TABLE_BEGIN)
        doc = head + block + rest.partition(TABLE_END)[2]
    else:
        doc = doc.rstrip("\n") + "\n\n" + block + "\n"
    atomic_write_text(path, doc)  # a kill mid-write leaves the old document
