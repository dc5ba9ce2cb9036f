"""GRPO fine-tuning, the paper's Algorithm 1.

Per iteration: pick a rolling window of scenes from the pool; collect episodes with the
current policy in batched MJX envs, scoring every sampled group with the depth-image reward
and storing it (memory tokens, goal embedding, chain, rewards, occupancy grids) in the
disk-backed buffer; run E epochs of jitted GRPO updates, every U minibatches scoring the
params on a fixed set of buffer observations (fresh samples, no env steps) and keeping the
best by the score smoothed over a centred window; start the next iteration from the best.
Each chunk of U minibatches is read from the buffer and dispatched while the device still
runs the last one (`_dispatch_ahead`).

The run directory holds ``metrics.jsonl`` (one record per iteration), TensorBoard logs,
``metrics.png``, orbax checkpoints of the trainable state after each iteration
(``checkpoints/``) and of the best one (``best/``), and ``run.json`` (config and policy
source: the frozen parameters are rebuilt from it, never duplicated per checkpoint). A resumed
run keeps its policy and settings (`check_resumable`). While an iteration collects, ``collect/``
holds a snapshot of it (env states, finished episodes, the buffer's index) every minute and
at a deadline, so a run stopped mid-iteration goes on from its last snapshot if ``buffer/`` is
still there (same machine), else collects that iteration afresh. A process's first collection
compiles the update's programs meanwhile, in a background thread (`Trainer._compile_update_meanwhile`).
"""
from __future__ import annotations

import dataclasses
import functools
import json
import math
import shutil
import threading
import time
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from jaxnav import freeze, pretrained, reward, sampler
from jaxnav.buffer import GroupBuffer
from jaxnav.collect import (Collector, CollectConfig, NonFiniteRewards, SnapshotMismatch, clear_progress,
                            load_progress, save_progress)
from jaxnav.config import PolicyConfig, policy_preset, to_dict
from jaxnav.fileio import atomic_write_json, directory_lock
from jaxnav.grpo import GRPOConfig
from jaxnav.runlog import (CentredBest, Checkpoints, DeadlineReached, MetricsLog, plain_record, plot_metrics,
                           policy_digest)
from jaxnav.update import (BATCH_KEYS, UpdateConfig, check_finite, create_train_state, data_mesh, make_update,
                           replicate)

SNAPSHOT_S = 60.0  # seconds between snapshots of a collection in progress; no iteration starts closer to a deadline
_EXTREMES = {"ratio_min": np.min, "ratio_max": np.max, "adv_abs_max": np.max}
# settings that change how a run computes, not what (the same numbers up to rounding): a resumed run
# may take others, and each iteration's record logs the ones it ran with
EXECUTION_SETTINGS = {"update": ("micro_groups",)}
PLOT_KEYS = ["mean_reward", "success_rate", "best_score", "loss", "approx_kl", "clip_fraction", "zero_spread_fraction"]


@dataclass(frozen=True)
class TrainConfig:
    policy: str = "navdp"  # policy preset used when no checkpoint is given
    iterations: int = 8  # M
    scene_pool: tuple[str, ...] = tuple(f"cluttered-hard:{i}" for i in range(8))
    window: int = 4  # scenes per iteration, rolling over the pool
    collect: CollectConfig = field(default_factory=CollectConfig)
    grpo: GRPOConfig = field(default_factory=GRPOConfig)
    update: UpdateConfig = field(default_factory=UpdateConfig)
    reward: reward.RewardConfig = field(default_factory=reward.RewardConfig)
    eval_every: int = 4  # U: minibatches between best-checkpoint scores
    eval_groups: int = 64  # buffer observations scored (fixed per iteration, spread over the buffer)
    best_window: int = 5  # scores smoothed over this many evaluations
    seed: int = 0

    def __post_init__(self):
        if self.best_window < 1 or self.best_window % 2 == 0:
            raise ValueError(f"best_window must be a positive odd number (a centred window), got {self.best_window}")
        if self.grpo.old_logp == "stored" and (self.collect.precision != self.update.precision
                                               or self.collect.precision.startswith("bf16")):
            raise ValueError(
                f"grpo.old_logp='stored' needs the collection and the update at one precision, not a bf16 one: got "
                f"collect.precision={self.collect.precision!r}, update.precision={self.update.precision!r} (the "
                "first ratio would not be 1); make them equal or use old_logp='recomputed'")

    def scenes_for(self, iteration: int) -> tuple[str, ...]:
        """The rolling window of iteration ``iteration``."""
        n = len(self.scene_pool)
        return tuple(self.scene_pool[(iteration + j) % n] for j in range(min(self.window, n)))


def paper() -> TrainConfig:
    return TrainConfig()


def paper_home() -> TrainConfig:
    """The paper's settings on a pool of `home` scenes."""
    return TrainConfig(scene_pool=tuple(f"home:{i}" for i in range(8)))


def tiny() -> TrainConfig:
    """A CPU-sized run: tiny policy, two short iterations on the same two scenes."""
    return TrainConfig(
        policy="tiny", iterations=2, scene_pool=("cluttered-easy:0", "cluttered-easy:1"), window=2,
        collect=CollectConfig(episodes=2, num_envs=2, max_episode_time=3.0, max_ticks=200, episodes_per_scene=8),
        grpo=GRPOConfig(lr=1e-3, minibatch_groups=16, epochs=2, capacity_episodes=16),
        update=UpdateConfig(micro_groups=8), eval_every=2, eval_groups=16, best_window=3)


TRAIN_PRESETS = {"paper": paper, "paper-home": paper_home, "tiny": tiny}


def update_metrics(history: list[dict]) -> dict[str, float]:
    """An iteration's per-minibatch update metrics (a list of chunks, each key [n]) as scalars: the
    extremes (ratio_min, ratio_max, adv_abs_max) by their extreme, the rest by the mean; ``finite`` dropped."""
    merged = {k: np.concatenate([np.atleast_1d(h[k]) for h in history]) for k in history[0] if k != "finite"}
    return {k: float(_EXTREMES.get(k, np.mean)(v)) for k, v in merged.items()}


class TrainingDiverged(RuntimeError):
    """A non-finite reward, loss or score: the run stops, the best checkpoint is kept."""


def _keys(seed: int, iteration: int) -> dict:
    names = ("collect", "update", "score")
    return dict(zip(names, jax.random.split(jax.random.fold_in(jax.random.key(seed), iteration), len(names))))


SCORE_KEYS = ("memory", "goal_embed", "rewards", "target", "occ", "infl")  # the group keys a score reads


@functools.lru_cache(maxsize=8)
def make_scorer(policy_cfg: PolicyConfig, precision: str, reward_cfg: reward.RewardConfig):
    """Jitted mean reward of fresh samples on stored observations (memory, goal embedding, reward target, grids), sampled in
    ``precision`` as the collection samples; one per policy, precision and reward config and
    process (runs that differ only in seed or schedule share it)."""

    @jax.jit
    def score(params, groups, key):
        n, g = groups["rewards"].shape
        noise = sampler.draw_noise(key, policy_cfg, n, g)
        with sampler.precision_scope(precision):
            actions, _, _ = sampler.denoise(params, policy_cfg, groups["memory"], groups["goal_embed"], noise, precision)
        traj_xy = jnp.cumsum(actions / 4.0, axis=-2)[..., :2]
        terms = jax.vmap(lambda t, goal, occ, infl: reward.reward_terms(t, goal, occ, infl, reward_cfg))(
            traj_xy, groups["target"], groups["occ"], groups["infl"])
        return reward.total(terms).mean()

    return score


def _trainable_tree(state) -> dict:
    return {"trainable": state.trainable, "opt_state": state.opt_state, "step": state.step}


class Trainer:
    """Holds what persists across iterations; `run` executes the remaining iterations."""

    def __init__(self, cfg: TrainConfig, run_dir, params, policy_cfg: PolicyConfig, policy_source: str | None,
                 compile_ahead: bool = True):
        self.cfg, self.policy_cfg, self.compile_ahead = cfg, policy_cfg, compile_ahead
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.state = create_train_state(params, cfg.grpo)
        self.update = make_update(policy_cfg, cfg.grpo, cfg.update)
        self.score = make_scorer(policy_cfg, cfg.collect.precision, cfg.reward)
        self.collector = Collector(policy_cfg, cfg.collect, cfg.reward, cfg.grpo, pool=cfg.scene_pool)
        self.buffer = GroupBuffer(self.run_dir / "buffer", cfg.grpo.capacity_episodes)
        self.ckpt = Checkpoints(self.run_dir)
        self.log = MetricsLog(self.run_dir)
        self.best_tree = jax.device_get(_trainable_tree(self.state))
        self.start, self.pending, self.deadline = 0, None, None
        # a collection / an update ran in this process: its programs are compiled
        self.collected_here = self.updated_here = False
        self.compiling: threading.Thread | None = None  # the update's programs, while collecting
        self.compile_s: float | None = None  # how long that took, for the record
        atomic_write_json(self.run_dir / "run.json", {
            "train": to_dict(cfg), "policy_config": to_dict(policy_cfg),
            "policy_source": policy_source, "policy_digest": policy_digest(params)})

    # -- resume ----------------------------------------------------------------------------
    def resume(self) -> bool:
        """Continue from the last completed iteration and the next one's collection snapshot;
        False when there is neither."""
        restored = self.ckpt.restore(_trainable_tree(self.state))
        if restored is not None:
            self._resume_iteration(*restored)
        self.pending = self._pending_collection()
        return restored is not None or self.pending is not None

    def _pending_collection(self) -> dict | None:
        """The snapshot of iteration ``start``'s collection with its buffer loaded, if both are there."""
        try:
            record = load_progress(self.progress_dir, self.start)
            if record is not None:
                self.buffer.load(record["buffer"])
            return record
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as e:  # e.g. no buffer/ here
            tqdm.write(f"collection snapshot unusable ({type(e).__name__}: {e}): iteration {self.start} collects afresh")
            return None

    def _resume_iteration(self, it: int, tree, meta: dict) -> None:
        self._set_state(tree)
        self.best_tree = jax.device_get(tree)  # each iteration ends on (and saves) its best
        if self.ckpt.best_step() != it:  # killed between the two saves of iteration ``it``
            self.ckpt.save_best(it, self.best_tree, meta)
        self.start = it + 1
        self.log.truncate(lambda r: r.get("iteration", -1) <= it)
        if "record" in meta and not any(r.get("iteration") == it for r in self.log.read()):
            self.log.write(meta["record"])  # killed after the checkpoint, before the log line

    def _set_state(self, tree) -> None:
        self.state = replicate(self.state.replace(**tree), data_mesh())

    # -- one iteration ---------------------------------------------------------------------
    @property
    def progress_dir(self) -> Path:
        return self.run_dir / "collect"

    def _past_deadline(self) -> bool:
        return self.deadline is not None and time.monotonic() >= self.deadline

    def _snapshot(self, it: int, progress, stats: dict | None = None) -> None:
        save_progress(self.progress_dir, it, progress, self.buffer.state_dict(), stats)
        self.buffer.release()  # the shards only the replaced snapshot listed

    def _collect(self, it: int, keys) -> dict:
        """Collects iteration ``it`` (or goes on with its snapshot), then records it as collected
        so that a stop during the update redoes only the update."""
        pending, self.pending = self.pending, None
        if pending is not None and pending["stats"] is not None:
            return pending["stats"]
        scenes = self.cfg.scenes_for(it)
        try:
            try:
                stats = self._run_collection(it, keys, scenes, pending and pending["progress"])
            except SnapshotMismatch as e:
                tqdm.write(f"collection snapshot unusable ({e}): iteration {it} collects afresh")
                stats = self._run_collection(it, keys, scenes, None)
            self.collected_here = True
        except NonFiniteRewards as e:  # stopped at the first such tick, not after the whole collection
            raise TrainingDiverged(f"non-finite reward while collecting iteration {it}: {e}") from e
        if not math.isfinite(stats["mean_reward"]):
            raise TrainingDiverged(f"non-finite reward while collecting iteration {it}")
        stats |= {"scenes": list(scenes)}
        self._snapshot(it, None, stats)
        return stats

    def _run_collection(self, it: int, keys, scenes, start) -> dict:
        if start is None:
            clear_progress(self.progress_dir)
            self.buffer.clear()
        return self.collector.collect(
            self.state.params, scenes, self.buffer, keys["collect"], desc=f"iter {it} collect", start=start,
            snapshot=lambda p: self._snapshot(it, p), snapshot_s=SNAPSHOT_S, stop=self._past_deadline)

    def _check_update_fits(self, it: int) -> None:
        """After collecting in this call: DeadlineReached if the update would not end in time
        (`logged_seconds` per minibatch times this buffer's; the next call, resuming at the
        collected stage, starts with it)."""
        per = logged_seconds(self.log.read(), "update_time_s", self.updated_here or self.compiling is not None,
                             per="minibatches", compile_key="update_compile_s")
        need = per * self.buffer.num_minibatches(self.cfg.grpo.minibatch_groups) * self.cfg.grpo.epochs
        if self.deadline is not None and time.monotonic() + need > self.deadline:
            raise DeadlineReached(f"iteration {it} collected; its update (about {need:.0f} s) is left for the resume")

    def _compile_update_meanwhile(self) -> None:
        """Unless switched off (``compile_ahead``), an update ran in this process already, or the deadline is nearer than the longest
        logged update: compile the update's and the score's programs in a background thread while
        this call collects, for the buffer's layout (known once it holds a group). They are the
        process's (`make_update`, `make_scorer`), so the update then runs them without compiling:
        a cold call no longer compiles them after its collection."""
        need = logged_seconds(self.log.read(), "update_time_s", False, compile_key="update_compile_s") or 2 * SNAPSHOT_S
        if not self.compile_ahead or self.updated_here or self.compiling is not None or (
                self.deadline is not None and time.monotonic() + need > self.deadline):
            return
        self.compile_s = None
        self.compiling = threading.Thread(target=self._compile_update, name="compile-update", daemon=True)
        self.compiling.start()

    def _compile_update(self) -> None:
        cfg, me = self.cfg, threading.current_thread()
        while (batches := self.buffer.layout(cfg.eval_every, cfg.grpo.minibatch_groups, keys=BATCH_KEYS)) is None:
            if self.compiling is not me:  # handed off (`_await_compiling`) before the buffer had a group
                return
            time.sleep(0.2)
        t0 = time.perf_counter()
        try:
            self.update.lower(self.state, batches, jax.random.key(0), cfg.eval_every).compile()
            self.score.lower(self.state.params, self.buffer.layout(cfg.eval_groups, keys=SCORE_KEYS),
                             jax.random.key(0)).compile()
            _copy_tree.lower(_trainable_tree(self.state)).compile()
            self.compile_s = time.perf_counter() - t0
        except Exception as e:  # costs nothing but the try: the update compiles when it runs, as before
            tqdm.write(f"compiling the update while collecting failed ({type(e).__name__}: {e})")

    def _await_compiling(self, timeout: float | None = None) -> bool:
        """Waits for the background compile (at most ``timeout`` s); whether it is over."""
        thread, self.compiling = self.compiling, None
        if thread is not None:
            thread.join(timeout)
        return thread is None or not thread.is_alive()

    def _update(self, it: int, keys, overlap: bool = True) -> dict:
        """E epochs of updates; every U minibatches the params are scored on fixed buffer
        observations. The scores restart each iteration (new observations, new scale) with the
        starting params', and the iteration ends on the best by the centred moving average
        (`CentredBest`) of its own scores. With ``overlap`` each chunk of U minibatches is
        gathered from the buffer and dispatched before the last chunk's metrics, score and
        params are read back (`_dispatch_ahead`), so the host's reading and stacking run while
        the device updates; ``overlap=False`` waits for each chunk (the benchmark's baseline).
        Both compute the same."""
        cfg = self.cfg
        eval_groups = self.buffer.get(_spread(len(self.buffer), cfg.eval_groups), SCORE_KEYS)
        total = self.buffer.num_minibatches(cfg.grpo.minibatch_groups) * cfg.grpo.epochs
        batches = self.buffer.sample_minibatches(keys["update"], cfg.grpo.minibatch_groups, cfg.grpo.epochs,
                                                 BATCH_KEYS)  # only what the update reads
        best, t0 = CentredBest(cfg.best_window), time.perf_counter()
        if self.state.behaviour is not None:  # the params that collected this buffer
            self.state = self.state.replace(behaviour=jax.tree.map(jnp.copy, self.state.trainable))
        start_score = _finite_score(self.score(self.state.params, eval_groups, keys["score"]))
        best.add(start_score, jax.device_get(_trainable_tree(self.state)))
        history = []

        def dispatch(chunk):
            if self._past_deadline():
                raise DeadlineReached(f"update of iteration {it} stopped (it restarts on resume)")
            # a shorter last chunk is padded (no steps taken) so that one program runs every chunk
            padded = chunk + [chunk[-1]] * (cfg.eval_every - len(chunk))
            self.state, metrics = self.update(self.state, _stack(padded), keys["update"], len(chunk))
            score = self.score(self.state.params, eval_groups, keys["score"])
            return len(chunk), metrics, score, _copy_tree(_trainable_tree(self.state))  # the next call donates

        def read(out):
            n, metrics, score, tree = jax.device_get(out)
            metrics = jax.tree.map(lambda x: x[:n], metrics)
            try:
                check_finite(metrics)
            except FloatingPointError as e:
                raise TrainingDiverged(f"iteration {it}: {e}") from e
            history.append(metrics)
            best.add(_finite_score(score), tree)
            bar.update(n)

        with tqdm(total=total, desc=f"iter {it} update", leave=False) as bar:
            _dispatch_ahead(dispatch, read, _chunks(batches, cfg.eval_every), overlap)
        self.best_tree = best.finish()
        return update_metrics(history) | {
            "start_score": start_score, "scores": best.scores[1:], "best_score": best.best,
            "best_at": best.best_index, "update_time_s": time.perf_counter() - t0,
            "buffer_groups": len(self.buffer), "minibatches": total,
            "ratio_first": float(np.atleast_1d(history[0]["ratio_mean"])[0])}

    def iteration(self, it: int) -> dict:
        keys = _keys(self.cfg.seed, it)
        collected_earlier = self.pending is not None and self.pending["stats"] is not None
        if not collected_earlier:
            self._compile_update_meanwhile()
        record = {"iteration": it} | self._collect(it, keys)
        if not collected_earlier:
            self._check_update_fits(it)
        t0 = time.perf_counter()
        if not self._await_compiling(None if self.deadline is None else max(0.0, self.deadline - time.monotonic())):
            raise DeadlineReached(f"iteration {it} collected; the update's compile did not end by the deadline")
        record |= self._update(it, keys) | {f: getattr(getattr(self.cfg, k), f)
                                            for k, fs in EXECUTION_SETTINGS.items() for f in fs}
        if self.compile_s is not None:  # compiled while collecting: what an update compiling itself adds
            record["update_compile_s"], self.compile_s = self.compile_s, None
        self.updated_here = True
        self._set_state(self.best_tree)  # the next iteration starts from the best
        record["iteration_s"] = record["collect_time_s"] + time.perf_counter() - t0  # earlier calls' collecting too
        # the record rides in the checkpoint too, so a kill before the log line loses nothing
        meta = {"iteration": it, "best_score": record["best_score"], "best_at": record["best_at"],
                "record": plain_record(record)}
        self.ckpt.save(it, self.best_tree, meta)
        self.ckpt.save_best(it, self.best_tree, meta)
        self.log.write(record)
        clear_progress(self.progress_dir)
        plot_metrics(self.log.read(), PLOT_KEYS, self.run_dir / "metrics.png")
        return record

    def _iteration_estimate(self, unlogged_s: float = 0.0) -> float:
        """Seconds the next iteration (or only its update, when it is collected) is expected to
        take (`logged_seconds`); a whole iteration's programs count as compiled once both a
        collection and an update ran in this process. ``unlogged_s`` when this run logged none."""
        if self.pending is not None and self.pending["stats"] is not None:
            logged = logged_seconds(self.log.read(), "update_time_s", self.updated_here, compile_key="update_compile_s")
        else:
            logged = logged_seconds(self.log.read(), "iteration_s", self.updated_here and self.collected_here)
        return logged or unlogged_s

    def run(self, deadline: float | None = None, whole_iterations: bool = False,
            unlogged_iteration_s: float = 0.0) -> list[dict]:
        """The remaining iterations. With ``deadline`` (``time.monotonic()`` seconds) an iteration
        running at the deadline stops there (its collection snapshotted, or its update left whole
        for the resume); none starts afresh within ``SNAPSHOT_S`` of it. With ``whole_iterations``
        (nothing left on this machine will be resumed) none starts, or goes on from a snapshot,
        unless it would end in time (`_iteration_estimate`; ``unlogged_iteration_s`` is what one is
        taken to need while this run has logged none, e.g. other runs' mean)."""
        self.deadline = deadline
        out = []
        for it in tqdm(range(self.start, self.cfg.iterations), desc="GRPO iterations",
                       initial=self.start, total=self.cfg.iterations):
            if self.pending is None and deadline is not None and time.monotonic() + SNAPSHOT_S > deadline:
                tqdm.write(f"stopping before iteration {it}: too little time left (resume continues)")
                return out
            need = (self._iteration_estimate(unlogged_iteration_s)
                    if whole_iterations and deadline is not None else 0.0)
            if need and time.monotonic() + need > deadline:
                tqdm.write(f"stopping before iteration {it}: it would not end in time (about {need:.0f} s)")
                return out
            try:
                out.append(self.iteration(it))
            except DeadlineReached as e:
                tqdm.write(f"stopping at the deadline: {e} (resume continues)")
                self._set_state(self.best_tree)  # iteration ``it``'s start: a later run() goes on from there
                self.pending = self._pending_collection()
                return out
            self.start = it + 1
        shutil.rmtree(self.run_dir / "buffer", ignore_errors=True)
        return out

    def close(self) -> None:
        """Waits for a background compile, but not past the deadline."""
        self._await_compiling(None if self.deadline is None else max(0.0, self.deadline - time.monotonic()))
        self.ckpt.close()
        self.log.close()


def logged_seconds(log: list[dict], key: str, compiled: bool, per: str | None = None,
                   compile_key: str | None = None) -> float:
    """The seconds a logged stage (``key``) is expected to take again (with ``per``, a logged
    count such as ``"minibatches"``: the seconds per unit of it): the latest logged once its
    programs are ``compiled`` in this process, else the longest logged (a first run compiles),
    each with its compile logged apart (``compile_key``, when the stage's own time left it out)
    added; 0 with none logged."""
    extra = (lambda r: 0.0) if compiled or compile_key is None else (lambda r: r.get(compile_key, 0.0))
    times = [(r[key] + extra(r)) / (r[per] if per else 1) for r in log if key in r and (per is None or r.get(per))]
    return (times[-1] if compiled else max(times)) if times else 0.0


def _spread(n: int, k: int) -> np.ndarray:
    """``min(n, k)`` indices spread evenly over 0..n-1 (the scored observations cover the whole
    buffer: every episode stage, not only the first ticks of the oldest episodes)."""
    return np.unique(np.linspace(0, n - 1, min(n, k)).round().astype(np.int64))


def _chunks(iterator, n: int):
    chunk = []
    for item in iterator:
        chunk.append(item)
        if len(chunk) == n:
            yield chunk
            chunk = []
    if chunk:
        yield chunk


def _stack(groups: list[dict]) -> dict:
    return jax.tree.map(lambda *xs: np.stack(xs), *groups)


def _finite_score(score) -> float:
    s = float(score)
    if not math.isfinite(s):
        raise TrainingDiverged("non-finite score of the current parameters")
    return s


_copy_tree = jax.jit(lambda tree: jax.tree.map(jnp.copy, tree))  # one dispatch for the whole tree


def _dispatch_ahead(dispatch, read, items, overlap: bool = True) -> None:
    """``read(dispatch(item))`` for each item in order. With ``overlap`` item i + 1 is taken
    from ``items`` (a generator doing host work) and dispatched before item i's results are
    read, so the device runs item i meanwhile; else each is read before the next is taken."""
    pending = None
    for item in items:
        out = dispatch(item)
        if pending is not None:
            read(pending)
        pending = out
        if not overlap:
            read(pending)
            pending = None
    if pending is not None:
        read(pending)


def _base_policy(source: str) -> tuple[PolicyConfig, dict]:
    """Parameters named by a policy source: ``random:PRESET:SEED``, ``pretrained:NAME`` (a policy
    shipped in `jaxnav.pretrained`, found wherever the package is installed), a run dir or a
    checkpoint path."""
    source = pretrained.resolve(source)
    if (Path(source) / "run.json").exists():
        return load_run_policy(source)
    if source.startswith("random:"):
        from jaxnav.model.navdp import init_params
        _, preset, seed = source.split(":")
        pcfg = policy_preset(preset)
        return pcfg, init_params(pcfg, jax.random.key(int(seed)))
    from checkpoints_port import load_policy
    pcfg, params = load_policy(source)
    return pcfg, jax.tree.map(jnp.asarray, params)


def load_run_policy(run_dir) -> tuple[PolicyConfig, dict]:
    """The best parameters of a training run: its policy source merged with the best trainable state.

    Each iteration saves the params it ends on (its best) to ``checkpoints/`` and ``best/``
    alike, so a run dir that kept only ``checkpoints/`` (a run state packed for another machine)
    gives the same from its latest checkpoint."""
    run = json.loads((Path(run_dir) / "run.json").read_text())
    pcfg, params = _base_policy(run["policy_source"])
    if policy_digest(params) != run["policy_digest"]:
        raise ValueError(f"{run_dir}: its policy source {run['policy_source']!r} no longer holds the parameters "
                         "the run started from, so its frozen layers cannot be rebuilt")
    grpo_cfg = GRPOConfig(**run["train"]["grpo"])
    state = create_train_state(params, grpo_cfg)
    ckpt = Checkpoints(run_dir, create=False)
    try:
        like = _trainable_tree(state)
        best = ckpt.restore_best(like) if ckpt.best_step() is not None else ckpt.restore(like)
    finally:
        ckpt.close()
    if best is None:
        raise FileNotFoundError(f"{run_dir} has no checkpoint yet")
    merged = jax.device_get(freeze.merge(best[1]["trainable"], state.frozen))
    return pcfg, jax.tree.map(jnp.asarray, merged)  # default placement, like every other policy source


def initial_policy(cfg: TrainConfig, policy: str | None) -> tuple[PolicyConfig, dict, str]:
    """(config, params, source) from a checkpoint, converted dir or run dir, else a random policy."""
    if policy is None:
        source = f"random:{cfg.policy}:{cfg.seed}"
    else:
        source = policy if policy.startswith(("random:", "pretrained:")) else str(Path(policy).resolve())
    return (*_base_policy(source), source)


def trainable_count(cfg: TrainConfig) -> int:
    """Parameters the preset trains at the policy preset's size (no compute)."""
    from jaxnav.model.navdp import param_shapes
    shapes = param_shapes(policy_preset(cfg.policy))
    return freeze.count_trainable(shapes, freeze.trainable_mask(shapes, cfg.grpo.freeze))


def train(cfg: TrainConfig, run_dir, policy: str | None = None, resume: bool = False,
          deadline: float | None = None, whole_iterations: bool = False, compile_ahead: bool = True,
          unlogged_iteration_s: float = 0.0) -> list[dict]:
    """Run (or resume) GRPO fine-tuning; returns the metrics records of the iterations run
    (with ``deadline``, ``whole_iterations`` and ``unlogged_iteration_s``, see `Trainer.run`; ``compile_ahead=False``: the
    update compiles when it first runs, not during the first collection). A resumed run starts from its own policy unless
    ``policy`` is given, which must hold the same parameters (`check_resumable`). The run
    directory is locked meanwhile: a second trainer there is refused (`DirectoryBusy`)."""
    with directory_lock(run_dir, "training run"):
        trainer = _trainer(cfg, run_dir, policy, resume, compile_ahead)
        try:
            if resume and not trainer.resume():
                tqdm.write(f"nothing to resume in {run_dir}: starting fresh")
            return trainer.run(deadline, whole_iterations, unlogged_iteration_s)
        finally:
            trainer.close()


def _trainer(cfg: TrainConfig, run_dir, policy: str | None, resume: bool, compile_ahead: bool = True) -> Trainer:
    run = _resumable_run(run_dir) if resume else None
    if not resume and _holds_a_run(run_dir):
        raise FileExistsError(f"{run_dir} already holds a run (checkpoints, a collection snapshot or metrics): "
                              "resume it, or start the new run in another directory")
    if run is not None and policy is None:
        policy = run["policy_source"]
    pcfg, params, source = initial_policy(cfg, policy)
    if run is not None:
        check_resumable(run, cfg, source, params, run_dir)
    return Trainer(cfg, run_dir, params, pcfg, source, compile_ahead)


def _holds_a_run(run_dir) -> bool:
    d = Path(run_dir)
    return (any((d / "checkpoints").glob("*")) or any((d / "best").glob("*"))
            or (d / "collect" / "progress.json").exists() or (d / "metrics.jsonl").exists())


def _resumable_run(run_dir) -> dict | None:
    """``run.json`` of a run that has checkpoints or a collection snapshot (None otherwise)."""
    run_file = Path(run_dir) / "run.json"
    has_ckpt = any(p.name.isdigit() for p in (Path(run_dir) / "checkpoints").glob("*"))
    has_snapshot = (Path(run_dir) / "collect" / "progress.json").exists()
    if not (has_ckpt or has_snapshot):
        return None
    if not run_file.exists():
        raise FileNotFoundError(f"cannot resume {run_dir}: it holds checkpoints or a collection snapshot "
                                "but no run.json (its settings and policy), so nothing can be checked")
    return json.loads(run_file.read_text())


def check_resumable(run: dict, cfg: TrainConfig, source: str, params, run_dir) -> None:
    """ValueError unless the policy is the run's own (same source, or same parameters found
    elsewhere: `policy_digest`) and ``cfg`` its settings in all but ``iterations`` (a run may be
    extended) and the `EXECUTION_SETTINGS`."""
    theirs, mine = _what_it_computes(run["train"]), _what_it_computes(json.loads(json.dumps(to_dict(cfg))))
    differ = sorted(k for k in theirs.keys() | mine.keys() if k != "iterations" and theirs.get(k) != mine.get(k))
    if differ:
        raise ValueError(f"cannot resume {run_dir}: its settings differ in {', '.join(differ)} "
                         f"(resume with the preset and overrides it was started with)")
    if policy_digest(params) != run["policy_digest"]:
        if source == run["policy_source"]:
            raise ValueError(f"cannot resume {run_dir}: {source!r} no longer holds the parameters the run "
                             "started from (its frozen layers would change)")
        raise ValueError(f"cannot resume {run_dir}: it was started from other parameters "
                         f"({run['policy_source']!r}); leave the policy out to resume with its own")


def _what_it_computes(settings: dict) -> dict:
    """A run's settings (``to_dict`` of its `TrainConfig`) without the `EXECUTION_SETTINGS`."""
    return {k: {f: x for f, x in v.items() if f not in EXECUTION_SETTINGS[k]} if k in EXECUTION_SETTINGS else v
            for k, v in settings.items()}


def replace_nested(cfg, **overrides):
    """dataclasses.replace that accepts ``section__field=value`` for nested configs."""
    top, nested = {}, {}
    for k, v in overrides.items():
        if "__" in k:
            sec, f = k.split("__", 1)
            nested.setdefault(sec, {})[f] = v
        else:
            top[k] = v
    for sec, kw in nested.items():
        top[sec] = dataclasses.replace(getattr(cfg, sec), **kw)
    return dataclasses.replace(cfg, **top)
