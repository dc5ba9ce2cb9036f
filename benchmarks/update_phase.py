"""The GRPO update phase (E epochs over the buffer, the params scored every U minibatches): each
chunk of U minibatches dispatched before the last chunk's results are read, vs waiting.

    python -m benchmarks.update_phase --preset paper --policy pretrained:navdp_small --groups 4096   # GPU
    python -m benchmarks.update_phase --preset tiny --groups 48 --repeats 1                         # CPU smoke

Builds the preset's trainer (its policy, update, scorer and disk-backed buffer) and fills the buffer
with ``--groups`` groups: chains the policy samples in float32 for random conditioning tokens
(`benchmarks.grpo_update.make_batches`), random rewards, occupancy grids and targets (what the
update and the score cost does not depend on the values). One phase compiles; then ``--repeats``
phases per mode, alternating (each mode first in turn), each from the same starting state. Both
modes compute the same (the script checks their scores). The baseline is today's phase waiting
for each chunk, not the code before dispatching ahead (which also read every field of the
buffer): the ratio is what dispatching ahead alone gives. Reported: ms per minibatch (the phase's time over its
minibatches, scoring and reading the buffer included, as the training log's ``update_time_s``)
and groups/s per epoch (buffer groups x epochs / phase time), medians over the repeats.
"""
from __future__ import annotations

import statistics
import tempfile
import time

import jax
import numpy as np

from benchmarks.collection import parser, preset
from benchmarks.grpo_update import make_batches
from benchmarks.sampling import report
from jaxnav import train

MODES = {"waits for each chunk": False, "dispatches ahead": True}


def synthetic_groups(trainer: train.Trainer, n: int, seed: int = 0) -> dict:
    """``n`` groups in the collection's layout, a leading axis n on every leaf."""
    pcfg, gcfg, rcfg = trainer.policy_cfg, trainer.cfg.grpo, trainer.cfg.reward
    m = gcfg.minibatch_groups
    batches = make_batches(pcfg, gcfg, trainer.state.params, -(-n // m), pcfg.num_samples, seed)
    groups = jax.tree.map(lambda x: x.reshape(-1, *x.shape[2:])[:n], batches)
    rng = np.random.default_rng(seed)
    grid = lambda: rng.random((n, *rcfg.grid_shape)) < 0.1
    return groups | {"occ": grid(), "infl": grid(), "target": rng.uniform(-3, 3, (n, 2)).astype(np.float32)}


def fill(trainer: train.Trainer, groups: dict) -> None:
    """The groups into the trainer's buffer, spread over its capacity's episodes."""
    n = len(groups["rewards"])
    per_episode = -(-n // trainer.cfg.grpo.capacity_episodes)
    trainer.buffer.add_batch(groups, np.arange(n) // per_episode)
    trainer.buffer.flush()


def time_modes(trainer: train.Trainer, repeats: int) -> dict[str, list[dict]]:
    """Each mode's update-phase records, ``repeats`` times, alternating, after one compiling phase."""
    start = jax.device_get(train._trainable_tree(trainer.state))
    keys = train._keys(trainer.cfg.seed, 0)
    runs = {mode: [] for mode in MODES}
    for i in range(repeats + 1):
        order = list(MODES.items()) if i % 2 else list(MODES.items())[::-1]  # each mode first in turn
        for mode, overlap in order:
            trainer._set_state(start)
            record = trainer._update(0, keys, overlap=overlap)
            if i:  # the first round compiles
                runs[mode].append(record)
    for a, b in zip(*(runs[m] for m in MODES)):
        if not np.allclose(a["scores"], b["scores"], rtol=1e-5, atol=1e-5):
            raise AssertionError(f"the two modes scored differently: {a['scores']} vs {b['scores']}")
    return runs


def mode_table(runs: dict[str, list[dict]], epochs: int) -> list[str]:
    """Rows of the two modes (medians over the repeats) and the ratio line."""
    sec = {m: statistics.median(r["update_time_s"] for r in rs) for m, rs in runs.items()}
    lines = ["| mode | buffer groups | minibatches | phase s (median) | ms / minibatch | groups/s per epoch |",
             "|---|---|---|---|---|---|"]
    for mode, rs in runs.items():
        r = rs[0]
        lines.append(f"| {mode} | {r['buffer_groups']} | {r['minibatches']} | {sec[mode]:.2f} | "
                     f"{1e3 * sec[mode] / r['minibatches']:.1f} | {r['buffer_groups'] * epochs / sec[mode]:.0f} |")
    base, fast = (sec[m] for m in MODES)
    return lines + ["", f"Dispatching ahead: {base / fast:.2f}x the groups/s of waiting, same run."]


def main(argv=None):
    ap = parser(__doc__)
    ap.add_argument("--groups", type=int, default=4096, help="groups in the buffer")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    if args.repeats < 1 or args.groups < 1:
        ap.error(f"--repeats and --groups must be at least 1, got {args.repeats} and {args.groups}")
    cfg = preset(ap, args)
    pcfg, params, source = train.initial_policy(cfg, args.policy)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        trainer = train.Trainer(cfg, d, params, pcfg, source, compile_ahead=False)
        try:
            fill(trainer, synthetic_groups(trainer, args.groups))
            runs = time_modes(trainer, args.repeats)
        finally:
            trainer.close()
    g = cfg.grpo
    lines = [f"### GRPO update phase, preset `{args.preset}`, policy `{source}` on {jax.devices()[0].device_kind} "
             f"({time.strftime('%Y-%m-%d')})", "",
             f"{g.freeze}, K' = {g.k_prime}, {g.minibatch_groups} groups a minibatch, micro-batch "
             f"{cfg.update.micro_groups}, {cfg.update.precision}; {g.epochs} epochs; scored every "
             f"{cfg.eval_every} minibatches on {cfg.eval_groups} groups; median of {args.repeats} phases per "
             f"mode, alternating, after one compiling phase each (whole run {time.perf_counter() - t0:.0f} s).", ""]
    report(lines + mode_table(runs, g.epochs), args.write)


if __name__ == "__main__":
    main()
