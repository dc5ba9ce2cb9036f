"""The GRPO update: one jitted call runs S minibatches as a ``lax.scan``, data parallel.

Group batch layout (one row per observation group; what `GroupBuffer` stores):

  memory      [N, Q, D]          conditioning tokens of the observation (float32)
  goal_embed  [N, D]             goal embedding (zeros for ``nogoal``)
  chain_x     [N, G, K+1, T, A]  the sampled reverse chain (``Chain.x``)
  logp_old    [N, G]             sampling-time log-likelihood of the last K' reverse steps,
                                 ``Chain.log_prob[..., -K':].sum(-1)`` (read with old_logp "stored";
                                 "recomputed" recomputes it under ``TrainState.behaviour``)
  rewards     [N, G]

``update`` takes S minibatches stacked on a leading axis: every leaf [S, M, ...] with
M = ``GRPOConfig.minibatch_groups`` (S = epochs x minibatches for a whole buffer, or a chunk
of that when the buffer does not fit on the device). Each minibatch is one optimiser step;
its gradient is accumulated over micro-batches of ``UpdateConfig.micro_groups`` groups (a
``lax.scan``), which bounds the activation memory. Only the trainable subtree (see
`jaxnav.freeze`) is differentiated, so the frozen lower decoder layers run forward only.

Devices: a 1-D mesh ``('data',)`` over all devices; the group axis M is sharded, the state
replicated, and XLA's partitioner all-reduces the gradient of the (sharded) mean loss. The
same function serves 1 or N devices of one host (`Trainer` feeds it so). Several hosts are not wired
into `Trainer`: `shard_batches` builds the global minibatches from each process's share (tested
with one process), and the processes would need `jax.distributed.initialize()` first.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from jaxnav import freeze
from jaxnav.config import PolicyConfig
from jaxnav.grpo import GRPOConfig, group_advantages, grpo_loss, reward_metrics
from jaxnav.sampler import chain_log_prob

BATCH_KEYS = ("memory", "goal_embed", "chain_x", "logp_old", "rewards")


@dataclass(frozen=True)
class UpdateConfig:
    """How the update is computed (not what it computes)."""

    micro_groups: int = 16  # groups per gradient-accumulation step, over all devices
    # a `jaxnav.sampler.PRECISIONS` key for the chain likelihood; tf32 (float32 on CPU) keeps
    # the first ratio ~1 against float32 sampling, bf16 does not (see benchmarks/grpo_update.py)
    precision: str = "tf32"


@struct.dataclass
class TrainState:
    """What the update carries; replicated over the mesh, donated to each update call."""

    trainable: dict  # the trainable subtree of the params (`freeze.partition`)
    frozen: dict  # everything else; passed through untouched
    opt_state: optax.OptState  # of the trainable subtree only
    step: jax.Array  # optimiser steps taken
    reference: dict | None = None  # trainable subtree of the KL reference (kl_beta > 0)
    behaviour: dict | None = None  # trainable subtree that collected the batch (old_logp "recomputed")

    @property
    def params(self) -> dict:
        return freeze.merge(self.trainable, self.frozen)


def create_train_state(params, cfg: GRPOConfig, preset: str | int | None = None,
                       mesh: Mesh | None = None) -> TrainState:
    """A fresh state for ``params``, replicated over ``mesh`` (default `data_mesh()`).

    preset: a `freeze.PRESETS` key or a number of top decoder layers; default ``cfg.freeze``.
    The state holds copies, so donating it to `make_update`'s function leaves ``params`` alive.
    """
    params = jax.tree.map(jnp.copy, params)
    trainable, frozen = freeze.partition(params, freeze.trainable_mask(params, cfg.freeze if preset is None else preset))
    state = TrainState(trainable=trainable, frozen=frozen, opt_state=freeze.make_optimizer(cfg).init(trainable),
                       step=jnp.zeros((), jnp.int32),
                       reference=jax.tree.map(jnp.copy, trainable) if cfg.kl_beta > 0 else None,
                       behaviour=jax.tree.map(jnp.copy, trainable) if cfg.old_logp == "recomputed" else None)
    return replicate(state, data_mesh() if mesh is None else mesh)


def groups_from_samples(samples, rewards, k_prime: int) -> dict:
    """The batch layout of B observation groups from `sampler.Samples` and rewards [B, G].

    Works on numpy or jax arrays alike (numpy in, numpy out).
    """
    chain = samples.chain
    return {
        "memory": samples.memory.astype(np.float32),
        "goal_embed": samples.goal_embed.astype(np.float32),
        "chain_x": chain.x.astype(np.float32),
        "logp_old": chain.log_prob[..., -k_prime:].sum(-1).astype(np.float32),
        "rewards": rewards.astype(np.float32),
    }


def data_mesh(devices=None) -> Mesh:
    """A 1-D ``('data',)`` mesh over ``devices`` (default: all devices of all processes)."""
    return Mesh(np.asarray(jax.devices() if devices is None else devices), ("data",))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Stacked minibatches [S, M, ...]: the group axis M is split over ``'data'``."""
    return NamedSharding(mesh, P(None, "data"))


def replicate(tree, mesh: Mesh):
    """``tree`` replicated on every device of ``mesh`` (it may share ``tree``'s buffers). Use it
    on a restored `TrainState`: the update expects that placement, else it compiles again."""
    return jax.device_put(tree, NamedSharding(mesh, P()))


def shard_batches(batches, mesh: Mesh):
    """Global arrays from each process's share of the groups ([S, M / processes, ...])."""
    sharding = batch_sharding(mesh)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), batches)


def _to_micro(x, n_micro: int):
    """[M, ...] -> [n_micro, M / n_micro, ...]; micro-batch j holds groups j, j + n_micro, ...

    so that a device's contiguous block of M stays on that device in every micro-batch.
    """
    return jnp.swapaxes(x.reshape(x.shape[0] // n_micro, n_micro, *x.shape[1:]), 0, 1)


def _from_micro(x):
    return jnp.swapaxes(x, 0, 1).reshape(-1, *x.shape[2:])


@functools.lru_cache(maxsize=8)
def make_update(policy_cfg: PolicyConfig, grpo_cfg: GRPOConfig, update_cfg: UpdateConfig = UpdateConfig(),
                mesh: Mesh | None = None):
    """``update(state, batches, key, steps=None) -> (state, metrics)``, jitted with the state
    donated; one per configuration and process (trainers of one process share its compiled programs).

    batches: the layout above stacked to [S, M, ...] (numpy is fine; several processes: use
    `shard_batches`). Only the first ``steps`` minibatches (default all S) step the state: a
    shorter last chunk is padded to S and runs in the same compiled program; the padding's
    metrics are computed and to be dropped. key is unused (the chains are stored and the minibatches arrive
    shuffled); it keeps the ``update(state, batch, key)`` signature. metrics: one entry per
    minibatch, each [S]: grpo_loss's metrics (loss, approx_kl, clip_fraction, ratio and
    advantage stats), reward_metrics (zero_spread_fraction, ...), grad_norm (before the
    clip) and ``finite``. A minibatch whose rewards, loss or gradient are not finite leaves
    the state as it was (``finite`` False); see `check_finite`.
    """
    mesh = data_mesh() if mesh is None else mesh
    m, mg = grpo_cfg.minibatch_groups, update_cfg.micro_groups
    if m % mg or mg % mesh.size:
        raise ValueError(f"micro_groups ({mg}) must divide minibatch_groups ({m}) and be a multiple of "
                         f"the device count ({mesh.size})")
    n_micro = m // mg
    optimizer = freeze.make_optimizer(grpo_cfg)
    micro_sharding = batch_sharding(mesh)  # [n_micro, micro_groups, ...] splits like [S, M, ...]

    def log_probs(trainable, frozen, b):
        logp = chain_log_prob(freeze.merge(trainable, frozen), policy_cfg, b["memory"], b["goal_embed"],
                              b["chain_x"], grpo_cfg.k_prime, grpo_cfg.std_floor, update_cfg.precision)
        return logp.sum(-1)

    def advantages(rewards):
        return group_advantages(rewards, grpo_cfg.adv_eps, grpo_cfg.normalize_advantages)

    def reference_log_probs(state, b):
        if state.reference is None:
            return None
        return jax.lax.stop_gradient(log_probs(state.reference, state.frozen, b))

    def old_log_probs(state, b):
        if state.behaviour is None:
            return b["logp_old"]
        return jax.lax.stop_gradient(log_probs(state.behaviour, state.frozen, b))

    def micro_loss(trainable, state, b):
        logp_new, logp_old = log_probs(trainable, state.frozen, b), old_log_probs(state, b)
        logp_ref = reference_log_probs(state, b)
        loss, _ = grpo_loss(logp_new, logp_old, advantages(b["rewards"]), grpo_cfg, logp_ref)
        return loss, (logp_new, logp_old, logp_ref)

    def minibatch_grads(state, b):
        """Mean gradient over the micro-batches of one minibatch, and its log-likelihoods."""
        micro = jax.lax.with_sharding_constraint(jax.tree.map(lambda x: _to_micro(x, n_micro), b), micro_sharding)

        def accumulate(grads, mb):
            (_, aux), g = jax.value_and_grad(micro_loss, has_aux=True)(state.trainable, state, mb)
            return jax.tree.map(jnp.add, grads, g), aux

        zeros = jax.tree.map(jnp.zeros_like, state.trainable)
        grads, aux = jax.lax.scan(accumulate, zeros, micro)
        return jax.tree.map(lambda g: g / n_micro, grads), jax.tree.map(_from_micro, aux)

    def minibatch_step(state, xs):
        b, step_it = xs
        grads, (logp_new, logp_old, logp_ref) = minibatch_grads(state, b)
        _, metrics = grpo_loss(logp_new, logp_old, advantages(b["rewards"]), grpo_cfg, logp_ref)
        updates, opt_state = optimizer.update(grads, state.opt_state, state.trainable)
        stepped = state.replace(trainable=optax.apply_updates(state.trainable, updates), opt_state=opt_state,
                                step=state.step + 1)
        grad_norm = optax.tree.norm(grads)
        finite = jnp.isfinite(b["rewards"]).all() & jnp.isfinite(metrics["loss"]) & jnp.isfinite(grad_norm)
        state = jax.tree.map(lambda new, old: jnp.where(finite & step_it, new, old), stepped, state)
        return state, metrics | reward_metrics(b["rewards"]) | {"grad_norm": grad_norm, "finite": finite}

    def scan_update(state: TrainState, batches: dict, key: jax.Array, steps: jax.Array):
        del key
        n = batches["rewards"].shape[0]
        return jax.lax.scan(minibatch_step, state, ({k: batches[k] for k in BATCH_KEYS}, jnp.arange(n) < steps))

    replicated = NamedSharding(mesh, P())
    jitted = jax.jit(scan_update, in_shardings=(replicated, batch_sharding(mesh), replicated, replicated),
                     out_shardings=(replicated, replicated), donate_argnums=0)

    def steps_of(batches, steps):
        return np.int32(len(batches["rewards"]) if steps is None else steps)

    def update(state: TrainState, batches: dict, key: jax.Array, steps: int | None = None):
        return jitted(state, batches, key, steps_of(batches, steps))

    # the compiled program then takes ``steps`` as a fourth argument
    update.lower = lambda state, batches, key, steps=None: jitted.lower(state, batches, key, steps_of(batches, steps))
    return update


def check_finite(metrics) -> None:
    """Raise FloatingPointError naming the first minibatch whose update was skipped as non-finite."""
    finite = np.asarray(metrics["finite"])
    if finite.all():
        return
    i = int(np.argmin(finite))
    bad = sorted(k for k, v in metrics.items() if not np.isfinite(np.asarray(v)[i]).all())
    raise FloatingPointError(f"non-finite GRPO update at minibatch {i} of {finite.size} "
                             f"(non-finite: {', '.join(bad) or 'gradient'}); the state keeps the last finite step")
