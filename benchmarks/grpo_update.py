"""GRPO update throughput (observation groups/s per epoch) and peak device memory.

The data are real chains: the policy samples G candidates for random conditioning tokens
in float32 (as collection would), so the first minibatch's ratio is ~1 in a float32 update and
``kl0`` / ``clip0`` show what a faster update precision costs against float32 sampling.
Batches are placed on the device(s) before timing; times are medians of ``--reps`` calls
(after a warm-up call) of one update over ``--minibatches`` minibatches of
``--minibatch-groups`` groups; groups/s = minibatches x groups / time.

``peak GiB`` is the process's peak so far (`memory_stats`, GPU only), so with several
configurations it is monotone: run a single configuration for its own peak. ``XLA GiB`` is
the compiled program's own arguments + temporaries, per configuration.

    python -m benchmarks.grpo_update --preset navdp --precisions tf32 --micro-groups 16   # GPU, one peak
    python -m benchmarks.grpo_update --preset navdp --precisions tf32,bf16 --micro-groups 16,32 --cache-probe
    python -m benchmarks.grpo_update --quick   # tiny preset on CPU

``--cache-probe`` adds rows for a policy made of only the trainable top layers, all of them
trained: the cost of an update that would read the frozen layers' output from a cache
(the cache's reads excluded), to weigh against the cache's size, printed per group.
"""
from __future__ import annotations

import argparse
import dataclasses
import re
import time
from types import SimpleNamespace

import jax
import numpy as np

from benchmarks.sampling import median_time, peak_memory_gib
from jaxnav import freeze, sampler, update
from jaxnav.config import policy_preset
from jaxnav.grpo import GRPOConfig
from jaxnav.model.navdp import random_params


def make_batches(cfg, grpo_cfg: GRPOConfig, params, minibatches: int, groups: int, seed: int = 0) -> dict:
    """[minibatches, M, ...] numpy batches: chains sampled in float32 for random conditioning
    tokens (the update's cost does not depend on where the tokens came from)."""
    rng = np.random.default_rng(seed)
    m = grpo_cfg.minibatch_groups
    floor = grpo_cfg.std_floor
    denoise = jax.jit(lambda p, mem, goal, z: sampler.denoise(p, cfg, mem, goal, z, std_floor=floor)[1])
    parts = []
    for i in range(minibatches):
        memory = rng.normal(size=(m, cfg.num_queries, cfg.token_dim)).astype(np.float32)
        goal = rng.normal(size=(m, cfg.token_dim)).astype(np.float32)
        noise = sampler.draw_noise(jax.random.key(seed + i), cfg, m, groups)
        chain = jax.device_get(denoise(params, memory, goal, noise))
        rewards = rng.normal(size=(m, groups)).astype(np.float32)
        samples = SimpleNamespace(memory=memory, goal_embed=goal, chain=chain)
        parts.append(update.groups_from_samples(samples, rewards, grpo_cfg.k_prime))
    return jax.tree.map(lambda *xs: np.stack(xs), *parts)


def bench(cfg, grpo_cfg, update_cfg, params, batches, reps: int) -> dict:
    mesh = update.data_mesh()
    fn = update.make_update(cfg, grpo_cfg, update_cfg, mesh)
    state = update.create_train_state(params, grpo_cfg, mesh=mesh)
    batches = jax.device_put(batches, update.batch_sharding(mesh))
    key = jax.random.key(0)
    t0 = time.perf_counter()
    steps = np.int32(jax.tree.leaves(batches)[0].shape[0])  # every minibatch steps
    compiled = fn.lower(state, batches, key, steps).compile()
    compile_s = time.perf_counter() - t0
    mem = compiled.memory_analysis()
    xla_gib = None if mem is None else (mem.argument_size_in_bytes + mem.temp_size_in_bytes) / 2**30
    state, first = compiled(state, batches, key, steps)  # the params that sampled the chains: ratio ~1
    first = jax.device_get(first)

    def run():
        nonlocal state
        state, metrics = compiled(state, batches, key, steps)
        jax.block_until_ready((state, metrics))

    sec = median_time(run, reps, warmup=1)
    n_mb = jax.tree.leaves(batches)[0].shape[0]
    return {"ms_per_minibatch": 1e3 * sec / n_mb, "groups_per_s": n_mb * grpo_cfg.minibatch_groups / sec,
            "compile_s": compile_s, "xla_gib": xla_gib, "peak_gib": peak_memory_gib(),
            "kl0": float(first["approx_kl"][0]), "clip0": float(first["clip_fraction"][0])}


def fmt(x, spec="{:.2f}"):
    return "-" if x is None else spec.format(x)


ROW = re.compile(r"^\| full \| (\S+) \| (\d+) \| ([0-9.]+) \|", re.M)


def fastest_micro(table: str, precision: str = "tf32", base: int = 16, gain: float = 0.1) -> int:
    """The micro-batch of this script's printed ``table`` (its ``full`` rows in ``precision``)
    whose minibatch is fastest, if that beats ``base``'s by at least ``gain``; else ``base``
    (also when ``base``'s row is missing: nothing to compare with)."""
    ms = {int(m): float(t) for p, m, t in ROW.findall(table) if p == precision}
    best = min(ms, key=ms.get, default=base)
    return best if base in ms and ms[best] <= (1 - gain) * ms[base] else base


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="navdp")
    ap.add_argument("--quick", action="store_true", help="tiny preset, G=4, small minibatches: a CPU smoke run")
    ap.add_argument("--freeze", default="FT5")
    ap.add_argument("--k-prime", type=int, default=7)
    ap.add_argument("--samples", type=int, default=16, help="G, candidates per group")
    ap.add_argument("--minibatch-groups", type=int, default=64)
    ap.add_argument("--minibatches", type=int, default=4, help="minibatches per update call")
    ap.add_argument("--micro-groups", default="16")
    ap.add_argument("--precisions", default="tf32,bf16")
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--cache-probe", action="store_true",
                    help="also time a policy of only the trainable top layers (all trained): what an update "
                         "reading the frozen layers' activations from a cache would cost, cache reads excluded")
    args = ap.parse_args(argv)
    if args.quick:
        args.preset, args.samples, args.minibatch_groups, args.minibatches, args.reps = "tiny", 4, 8, 2, 3
        args.micro_groups, args.precisions = "4,8", "float32"

    cfg = policy_preset(args.preset)
    grpo_cfg = GRPOConfig(k_prime=args.k_prime, minibatch_groups=args.minibatch_groups, freeze=args.freeze)
    params = random_params(cfg)
    batches = make_batches(cfg, grpo_cfg, params, args.minibatches, args.samples)
    n_train = freeze.count_trainable(params, freeze.trainable_mask(params, args.freeze))
    variants = [("full", cfg, grpo_cfg, params)]
    if args.cache_probe:
        top = cfg.replace(decoder_depth=freeze.PRESETS[args.freeze] or cfg.decoder_depth)
        variants.append(("top only", top, dataclasses.replace(grpo_cfg, freeze="FT-All"),
                         random_params(top)))
        cache_mib = args.samples * args.k_prime * cfg.predict_size * cfg.token_dim * 2 / 2**20
        print(f"A bf16 cache of the frozen layers' output: {cache_mib:.2f} MiB per group")
    dev = jax.devices()[0]
    print(f"GRPO update, preset {args.preset}, {args.freeze} ({n_train:,} trainable), G={args.samples}, "
          f"K'={args.k_prime}, {args.minibatch_groups} groups/minibatch, {args.minibatches} minibatches/call, "
          f"{jax.device_count()} x {dev.device_kind}\n")
    print("| decoder | precision | micro | ms / minibatch | groups/s | compile s | XLA GiB | peak GiB | kl0 | clip0 |")
    print("|---|---|---|---|---|---|---|---|---|---|", flush=True)
    for precision in args.precisions.split(","):
        for micro in (int(x) for x in args.micro_groups.split(",")):
            ucfg = update.UpdateConfig(micro_groups=micro, precision=precision)
            for name, vcfg, vgrpo, vparams in variants:
                r = bench(vcfg, vgrpo, ucfg, vparams, batches, args.reps)
                own = vcfg is cfg  # the probe did not sample the chains: its ratio means nothing
                ratio = f"{r['kl0']:.1e} | {r['clip0']:.3f}" if own else "- | -"
                print(f"| {name} | {precision} | {micro} | {r['ms_per_minibatch']:.1f} | {r['groups_per_s']:.0f} | "
                      f"{r['compile_s']:.0f} | {fmt(r['xla_gib'])} | {fmt(r['peak_gib'])} | {ratio} |", flush=True)


if __name__ == "__main__":
    main()
