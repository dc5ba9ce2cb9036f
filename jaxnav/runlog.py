"""Run bookkeeping: metrics (JSONL + TensorBoard + PNG plots) and atomic orbax checkpoints."""
from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import warnings
from collections import deque
from pathlib import Path

import jax
import numpy as np

from jaxnav.fileio import atomic_write, atomic_write_text


class DeadlineReached(Exception):
    """Work stopped at its deadline; what it had done is saved, and a resume goes on from there."""


class MetricsLog:
    """Appends one JSON object per record to ``metrics.jsonl`` (fsynced) and mirrors its scalars to
    TensorBoard at step ``record[step_key]``. tensorboardX writes from a background thread (on
    disk within ``FLUSH_S``, all of it at `close`), so a kill can cost the mirror its last
    records; ``metrics.jsonl`` is the record, and `truncate` (every resume) rebuilds the mirror
    from it."""

    FLUSH_S = 5

    def __init__(self, run_dir, name: str = "metrics.jsonl", tensorboard: bool = True, step_key: str = "iteration"):
        self.path = Path(run_dir) / name
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.step_key, self.tb_dir, self._tb = step_key, Path(run_dir) / "tb", None
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter
            except ImportError:  # metrics.jsonl stays the record; TensorBoard is a mirror
                warnings.warn("tensorboardX is not installed: no TensorBoard logs (metrics.jsonl is written)")
            else:
                self._writer = SummaryWriter
                self._tb = SummaryWriter(str(self.tb_dir), flush_secs=self.FLUSH_S)

    def write(self, record: dict) -> None:
        record = plain_record(record)
        with self.path.open("a") as f:
            f.write(json.dumps(record) + "\n")
            f.flush()
            os.fsync(f.fileno())
        self._mirror([record])

    def _mirror(self, records: list[dict]) -> None:
        if self._tb is None:
            return
        for record in records:
            for k, v in record.items():
                if k != self.step_key and isinstance(v, (int, float)) and not isinstance(v, bool):
                    self._tb.add_scalar(k, v, record[self.step_key])

    def read(self) -> list[dict]:
        """The complete records (a last line cut short by a killed write is skipped)."""
        out = []
        for line in self.path.read_text().splitlines() if self.path.exists() else []:
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
        return out

    def truncate(self, keep) -> None:
        """Keep only the records for which ``keep(record)`` holds (used when resuming); the
        TensorBoard mirror is rewritten to match."""
        kept = [r for r in self.read() if keep(r)]
        atomic_write_text(self.path, "".join(json.dumps(r) + "\n" for r in kept))
        if self._tb is not None:  # the mirror anew: exactly the kept records, none missing
            self._tb.close()
            shutil.rmtree(self.tb_dir, ignore_errors=True)
            self._tb = self._writer(str(self.tb_dir), flush_secs=self.FLUSH_S)
            self._mirror(kept)

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


def plain_record(record: dict) -> dict:
    """``record`` with numpy scalars as Python numbers and non-finite floats as strings (JSON-safe)."""
    return {k: _plain(v) for k, v in record.items()}


def _plain(v):
    if isinstance(v, (np.generic, np.ndarray)) and np.ndim(v) == 0:
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    return v


def plot_metrics(records: list[dict], keys: list[str], out_png, x: str = "iteration") -> None:
    """One panel per key against ``x``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [k for k in keys if any(isinstance(r.get(k), (int, float)) for r in records)]
    if not keys:
        return
    fig, axes = plt.subplots(len(keys), 1, figsize=(6, 2.2 * len(keys)), squeeze=False)
    for ax, k in zip(axes[:, 0], keys):
        pts = [(r[x], r[k]) for r in records if isinstance(r.get(k), (int, float)) and x in r]
        ax.plot(*zip(*pts), marker="o")
        ax.set_ylabel(k)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel(x)
    fig.tight_layout()
    atomic_write(out_png, lambda f: fig.savefig(f, format="png", dpi=100))
    plt.close(fig)


class CentredBest:
    """The best of a sequence of scored items by a centred moving average of ``window`` scores.

    Item i is credited with the mean of scores i - h .. i + h (h = window // 2, cut at the ends),
    so a score is judged with its neighbours on both sides: a poor newest score never wins because
    older low scores left a trailing window. An item is decided once its h right-hand neighbours are
    in (or at `finish`), so only the last h + 1 items are held.
    """

    def __init__(self, window: int = 5):
        if window < 1 or window % 2 == 0:
            raise ValueError(f"the smoothing window must be a positive odd number of scores (centred), got {window}")
        self.half = window // 2
        self.scores: list[float] = []
        self._pending = deque(maxlen=self.half + 1)  # items not yet decided, oldest first
        self.best, self.best_index, self.best_item = -math.inf, None, None

    def add(self, score: float, item) -> None:
        self.scores.append(float(score))
        self._pending.append(item)
        if len(self.scores) > self.half:
            self._decide(len(self.scores) - 1 - self.half)

    def finish(self):
        """Decide the last items (their windows cut at the end); returns the best item."""
        for i in range(max(0, len(self.scores) - self.half), len(self.scores)):
            self._decide(i)
        return self.best_item

    def _decide(self, i: int) -> None:
        item = self._pending[i - (len(self.scores) - len(self._pending))]
        smoothed = float(np.mean(self.scores[max(0, i - self.half):i + self.half + 1]))
        if smoothed > self.best:
            self.best, self.best_index, self.best_item = smoothed, i, item


class Checkpoints:
    """Orbax checkpoints of a pytree plus JSON metadata, written atomically.

    ``latest`` holds one checkpoint per iteration (the last few kept); ``best`` holds the best
    parameters so far, written after ``latest`` (so it is never ahead of it). Orbax finalises each step from a temporary directory, so a killed
    writer never leaves a checkpoint that looks complete.
    """

    def __init__(self, run_dir, max_to_keep: int = 2, create: bool = True):
        """``create=False`` for a reader: no empty ``checkpoints/`` or ``best/`` is left behind."""
        import orbax.checkpoint as ocp
        self._ocp = ocp
        opts = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=create)
        self.latest = ocp.CheckpointManager(Path(run_dir).resolve() / "checkpoints", options=opts)
        self.best = ocp.CheckpointManager(Path(run_dir).resolve() / "best",
                                          options=ocp.CheckpointManagerOptions(max_to_keep=1, create=create))

    def _save(self, mgr, step: int, tree, meta: dict) -> None:
        args = self._ocp.args.Composite(tree=self._ocp.args.StandardSave(tree), meta=self._ocp.args.JsonSave(meta))
        mgr.save(step, args=args, force=True)
        mgr.wait_until_finished()

    def save(self, step: int, tree, meta: dict) -> None:
        self._save(self.latest, step, tree, meta)

    def save_best(self, step: int, tree, meta: dict) -> None:
        self._save(self.best, step, tree, meta)

    def _restore(self, mgr, like, step=None):
        step = mgr.latest_step() if step is None else step
        if step is None:
            return None
        args = self._ocp.args.Composite(tree=self._ocp.args.StandardRestore(like), meta=self._ocp.args.JsonRestore())
        out = mgr.restore(step, args=args)
        return step, out["tree"], out["meta"]

    def restore(self, like, step=None):
        """(step, tree, meta) of the latest (or given) checkpoint, or None when there is none."""
        return self._restore(self.latest, like, step)

    def best_step(self) -> int | None:
        return self.best.latest_step()

    def restore_best(self, like):
        return self._restore(self.best, like)

    def close(self) -> None:
        self.latest.close()
        self.best.close()


def policy_digest(params) -> str:
    """SHA-256 of the parameters' paths, dtypes and values (identifies a policy wherever it lies)."""
    h = hashlib.sha256()
    for path, leaf in sorted(jax.tree_util.tree_flatten_with_path(params)[0], key=lambda x: jax.tree_util.keystr(x[0])):
        a = np.asarray(leaf)
        h.update(f"{jax.tree_util.keystr(path)}:{a.dtype}:{a.shape}".encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()
