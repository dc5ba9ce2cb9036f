"""Sampling throughput: the jitted JAX sampler vs the PyTorch reference, same run, same device.

One observation = encoders + G-candidate DDPM chain (K steps) + critic. Reports latency per
batch, trajectories/s, peak device memory, the fraction of the device's measured bf16
matmul rate reached (architecture FLOPs counted analytically), and the fast modes' error
against float32 on identical noise. The PyTorch baseline runs in a child process of the same
run on the same device, so the two frameworks never share a CUDA context.

    python -m benchmarks.sampling --batches 1,8,32,128 --write   # GPU
    python -m benchmarks.sampling --preset tiny --batches 1 --reps 2   # smoke
    python -m benchmarks.sampling --breakdown --batches 1,32 --precisions bf16   # where the time goes
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # leave room for the PyTorch baseline

import numpy as np
import jax
import jax.numpy as jnp

from jaxnav import sampler
from jaxnav.config import PolicyConfig, policy_preset
from jaxnav.model.navdp import random_params

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "RESULTS.md"


# -- FLOPs -------------------------------------------------------------------------------
def _attn_flops(t: int, s: int, d: int, kv_tokens: int) -> int:
    """q/out projections for t queries, k/v projections for kv_tokens, scores and mixing."""
    return 4 * t * d * d + 4 * kv_tokens * d * d + 4 * t * s * d


def navdp_flops(cfg: PolicyConfig, b: int, g: int) -> int:
    """Matmul FLOPs (2 per multiply-add) of one sampling call: B observations x G candidates."""
    d, v = cfg.token_dim, cfg.vit
    n = cfg.tokens_per_frame + 1
    vit = 2 * cfg.tokens_per_frame * v.patch**2 * 3 * d + v.depth * (
        _attn_flops(n, n, d, n) + 4 * n * d * v.mlp)
    q, m = cfg.num_queries, cfg.former_positions
    former = cfg.former_depth * (_attn_flops(q, q, d, q) + _attn_flops(q, m, d, m) + 4 * q * d * cfg.former_ff)
    encode = (cfg.memory_size + 1) * vit + former + 2 * q * d * d
    t, s = cfg.predict_size, cfg.cond_len
    layer = _attn_flops(t, t, d, t) + _attn_flops(t, s, d, 0) + 4 * t * d * cfg.decoder_ff
    static_kv = cfg.decoder_depth * 4 * (s - 1) * d * d
    per_candidate = (cfg.diffusion_steps + 1) * (cfg.decoder_depth * layer + 2 * t * d * 4)
    return b * (encode + static_kv + g * per_candidate)


# -- timing ------------------------------------------------------------------------------
def median_time(fn, reps: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def matmul_rate(n: int = 8192, reps: int = 10) -> float:
    """Measured bf16 matmul FLOP/s on the default device (random data)."""
    ka, kb = jax.random.split(jax.random.key(0))
    a = jax.random.normal(ka, (n, n), jnp.bfloat16)
    bm = jax.random.normal(kb, (n, n), jnp.bfloat16)
    f = jax.jit(lambda x, y: x @ y)
    return 2 * n**3 / median_time(lambda: f(a, bm).block_until_ready(), reps)


def make_inputs(cfg: PolicyConfig, b: int, g: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    s = cfg.image_size
    obs = sampler.Observation(
        images=jnp.asarray(rng.uniform(size=(b, cfg.memory_size, s, s, 3)), jnp.float32),
        depth=jnp.asarray(rng.uniform(0.1, 5.0, size=(b, s, s, 1)), jnp.float32),
        goal=jnp.asarray(np.concatenate([rng.uniform(0, 5, (b, 2)), np.ones((b, 1))], 1), jnp.float32))
    return obs, sampler.draw_noise(jax.random.key(seed), cfg, b, g)


def stage(msg: str) -> None:
    """A progress line on stderr, so a call cut off by its time limit still shows how far it got."""
    print(f"[sampling] {msg}", file=sys.stderr, flush=True)


def report(lines: list[str], write: bool) -> None:
    """Print a benchmark's Markdown section; with ``write``, append it to RESULTS.md."""
    text = "\n".join(lines) + "\n"
    print(text)
    if write:
        with RESULTS.open("a") as f:
            f.write("\n" + text)


def peak_memory_gib() -> float | None:
    stats = jax.devices()[0].memory_stats() or {}
    peak = stats.get("peak_bytes_in_use")
    return None if peak is None else peak / 2**30


def bench_jax(cfg, params_by_precision, b, g, reps, unroll=1):
    obs, noise = make_inputs(cfg, b, g)
    rows = {}
    for precision, params in params_by_precision.items():
        def run():
            return sampler.sample(params, cfg, obs, noise, precision=precision,
                                  unroll=unroll).trajectories.block_until_ready()
        stage(f"B={b} jax {precision}: compiling")
        t0 = time.perf_counter()
        try:  # an experimental mode (bf16-cudnn) that fails leaves the other rows standing
            run()
        except Exception as e:  # noqa: BLE001 - reported, the run goes on
            print(f"  B={b} jax {precision}: failed: {type(e).__name__}: {str(e)[:300]}", flush=True)
            continue
        compile_s = time.perf_counter() - t0
        rows[precision] = median_time(run, reps, warmup=1)
        print(f"  B={b} jax {precision}: first call (compile) {compile_s:.1f} s, median {rows[precision] * 1e3:.2f} ms",
              flush=True)
    return rows, peak_memory_gib()


def fast_mode_error(cfg, params_by_precision, b, g):
    """Max abs trajectory error (m) and critic error relative to max |critic| against float32
    (nothing unless float32 is among the modes timed)."""
    if "float32" not in params_by_precision:
        return {}
    obs, noise = make_inputs(cfg, b, g, seed=1)
    ref = sampler.sample(params_by_precision["float32"], cfg, obs, noise, precision="float32")
    out = {}
    for precision, params in params_by_precision.items():
        if precision == "float32":
            continue
        try:
            got = sampler.sample(params, cfg, obs, noise, precision=precision)
        except Exception:  # noqa: BLE001 - its failure was reported with the timings
            continue
        out[precision] = (float(jnp.max(jnp.abs(got.trajectories - ref.trajectories))),
                          float(jnp.max(jnp.abs(got.critic - ref.critic)) / jnp.max(jnp.abs(ref.critic))))
    return out


def breakdown(cfg, params, b, g, precision, reps):
    """Milliseconds of the sampler's parts, each its own program: encoders, per-layer cross
    keys/values, the K-step chain (which computes the cross keys/values again), and the critic
    pass; the parts' sum exceeds ``sample`` by that and by the extra launches."""
    obs, noise = make_inputs(cfg, b, g)
    with sampler.precision_scope(precision):
        encode = jax.jit(lambda p, o: sampler.encode(p, cfg, o, "pointgoal", precision))
        memory, goal = encode(params, obs)
        static = jax.jit(lambda p, m, gl: sampler._apply(sampler._model(cfg, precision), p,
                                                         sampler.NavDP.static_cond_kv, gl, m))
        chain = jax.jit(lambda p, m, gl, n: sampler.denoise(p, cfg, m, gl, n, precision)[0])
        kv = static(params, memory, goal)
        actions = chain(params, memory, goal, noise)
        critic = jax.jit(lambda p, a, kv: sampler.score(p, cfg, a, kv, precision))
        parts = {"encoders": lambda: encode(params, obs),
                 "cross k/v": lambda: static(params, memory, goal),
                 f"chain ({cfg.diffusion_steps} steps, with cross k/v)": lambda: chain(params, memory, goal, noise),
                 "critic": lambda: critic(params, actions, kv)}
        return {name: 1e3 * median_time(lambda: jax.block_until_ready(fn()), reps) for name, fn in parts.items()}


# -- PyTorch reference ------------------------------------------------------------------------
def torch_reference(cfg: PolicyConfig):
    import torch
    sys.path.insert(0, str(ROOT / "tests"))
    import torch_navdp
    device = "cuda" if torch.cuda.is_available() else "cpu"
    model = torch_navdp.random_init_(torch_navdp.NavDPTorch(cfg), 0).eval().to(device)
    return torch, model, device


def bench_torch(torch, model, device, cfg, b, g, reps):
    """NavDP-style eager PyTorch in float32, TF32 and bf16 autocast; seconds per call by mode."""
    obs, noise = make_inputs(cfg, b, g)
    args = [torch.as_tensor(np.asarray(a), device=device) for a in (obs.goal, obs.images, obs.depth)]
    init, steps = (torch.as_tensor(np.asarray(a), device=device) for a in (noise.init, noise.steps))
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    modes = {"float32": (False, None)}
    if device == "cuda":
        modes.update({"tf32": (True, None), "bf16-autocast": (True, torch.bfloat16)})
    out = {}
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    for name, (tf32, autocast) in modes.items():
        torch.backends.cuda.matmul.allow_tf32 = tf32
        torch.backends.cudnn.allow_tf32 = tf32

        def run():
            with torch.autocast(device_type=device, dtype=autocast, enabled=autocast is not None):
                model.predict_pointgoal_action(*args, init, steps)
            sync()
        out[name] = median_time(run, reps, warmup=1)
    mem = torch.cuda.max_memory_allocated() / 2**30 if device == "cuda" else None
    return out, mem


def jax_torch_device() -> str:
    """The torch device matching JAX's default backend."""
    return "cuda" if jax.default_backend() == "gpu" else "cpu"


def torch_baseline(preset: str, batches: list[int], g: int, reps: int, timeout_s: float) -> dict:
    """The PyTorch baseline in a process of its own (no CUDA context shared with JAX, which makes
    its inputs on the CPU there): {batch: ({mode: seconds}, peak GiB)}; {} if it fails or runs
    past ``timeout_s``, with the reason on stderr."""
    cmd = [sys.executable, "-m", "benchmarks.sampling", "--torch-worker", "--preset", preset,
           "--batches", ",".join(map(str, batches)), "--samples", str(g), "--reps", str(reps)]
    env = {**os.environ, "JAX_PLATFORMS": "cpu"}
    try:
        done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired as e:
        stage(f"PyTorch baseline: no result within {timeout_s:.0f} s; its last output: {(e.stderr or '')[-500:]!r}")
        return {}
    if done.returncode != 0:
        stage(f"PyTorch baseline failed (exit {done.returncode}): {done.stderr[-2000:]}")
        return {}
    result = json.loads(done.stdout.strip().splitlines()[-1])
    want = jax_torch_device()
    if result["device"] != want:  # a CPU torch against GPU JAX would inflate every ratio ~100x
        stage(f"PyTorch baseline ran on {result['device']}, JAX on {want}: no same-device baseline, none reported")
        return {}
    return {int(b): (times, mem) for b, (times, mem) in result["rows"].items()}


def torch_worker(args) -> None:
    """Child side of ``torch_baseline``: prints one JSON line {"device": torch device,
    "rows": {batch: [{mode: s}, peak GiB]}}."""
    cfg = policy_preset(args.preset)
    t0 = time.perf_counter()
    ref = torch_reference(cfg)
    stage(f"PyTorch baseline on {ref[2]} built in {time.perf_counter() - t0:.1f} s")
    rows = {}
    for b in (int(x) for x in args.batches.split(",")):
        rows[b] = bench_torch(*ref, cfg, b, args.samples, max(3, args.reps // 2))
        stage(f"PyTorch B={b}: {rows[b][0]}")
    print(json.dumps({"device": ref[2], "rows": rows}))


# -- report ------------------------------------------------------------------------------
def fmt(x, spec="{:.1f}"):
    return "-" if x is None else spec.format(x)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="navdp")
    ap.add_argument("--batches", default="1,8,32,128")
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--torch-batches", default=None, help="batches for the PyTorch baseline (default: all)")
    ap.add_argument("--precisions", default=None, help="default: float32,tf32,bf16 on GPU, float32 on CPU")
    ap.add_argument("--write", action="store_true", help="append the table to benchmarks/RESULTS.md")
    ap.add_argument("--breakdown", action="store_true", help="time the sampler's parts instead (JAX only)")
    ap.add_argument("--unroll", type=int, default=1, help="reverse steps per iteration of the compiled chain loop")
    ap.add_argument("--torch-timeout", type=float, default=600.0, help="seconds for the PyTorch baseline process")
    ap.add_argument("--torch-worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.torch_worker:
        return torch_worker(args)

    cfg, g = policy_preset(args.preset), args.samples
    batches = [int(x) for x in args.batches.split(",")]
    torch_batches = batches if args.torch_batches is None else [int(x) for x in args.torch_batches.split(",") if x]
    dev = jax.devices()[0]
    on_gpu = dev.platform == "gpu"
    precisions = (args.precisions or ("float32,tf32,bf16" if on_gpu else "float32")).split(",")
    params = random_params(cfg)
    by_precision = {p: sampler.cast_params(params, p) for p in precisions}
    stage("random weights drawn (host) and cast")
    if args.breakdown:
        return report_breakdown(cfg, by_precision, batches, g, args, dev)
    rate = matmul_rate() if on_gpu else None
    stage(f"bf16 matmul rate: {rate / 1e12:.0f} TFLOP/s" if rate else "no GPU: no matmul rate")
    torch_rows = torch_baseline(args.preset, torch_batches, g, args.reps, args.torch_timeout) if torch_batches else {}

    lines = [f"### Sampling, preset `{args.preset}`, G={g}, K={cfg.diffusion_steps}, unroll {args.unroll} on "
             f"{dev.device_kind} ({time.strftime('%Y-%m-%d')})", ""]
    if rate:
        lines.append(f"Measured bf16 matmul rate (8192^3, jnp): {rate / 1e12:.0f} TFLOP/s.")
    lines += ["", "| B | impl | mode | ms / call | traj/s | % bf16 peak | peak GiB |", "|---|---|---|---|---|---|---|"]
    speedups = []
    for b in batches:
        jax_times, jax_mem = bench_jax(cfg, by_precision, b, g, args.reps, args.unroll)
        flops = navdp_flops(cfg, b, g)
        for mode, sec in jax_times.items():
            util = None if rate is None else 100 * flops / sec / rate
            lines.append(f"| {b} | jax | {mode} | {sec * 1e3:.2f} | {b * g / sec:.0f} | {fmt(util)} | {fmt(jax_mem, '{:.2f}')} |")
        if b in torch_rows:
            torch_times, torch_mem = torch_rows[b]
            for mode, sec in torch_times.items():
                lines.append(f"| {b} | torch | {mode} | {sec * 1e3:.2f} | {b * g / sec:.0f} | - | {fmt(torch_mem, '{:.2f}')} |")
            best_jax, best_torch = min(jax_times.values()), min(torch_times.values())
            speedups.append(f"B={b}: {best_torch / best_jax:.1f}x (best JAX mode vs best PyTorch mode)")
        print("\n".join(lines[-(len(jax_times) + 3):]), flush=True)
    errors = fast_mode_error(cfg, by_precision, min(batches), g)
    lines += ["", "Speed-up in trajectories/s, same run: " + "; ".join(speedups) if speedups else ""]
    if set(torch_batches) - set(torch_rows):
        lines.append(f"PyTorch baseline missing for B = {sorted(set(torch_batches) - set(torch_rows))} (see stderr).")
    for mode, (traj_err, critic_err) in errors.items():
        lines.append(f"Fast mode `{mode}` vs float32 (same noise): max |trajectory error| {traj_err:.2e} m, "
                     f"critic error {critic_err:.2e} of max |critic|.")
    lines.append(f"FLOPs per observation (G={g}): {navdp_flops(cfg, 1, g) / 1e9:.1f} GFLOP (analytic).")
    report(lines, args.write)


def report_breakdown(cfg, by_precision, batches, g, args, dev):
    lines = [f"### Sampler breakdown, preset `{args.preset}`, G={g} on {dev.device_kind} ({time.strftime('%Y-%m-%d')})",
             "", "| B | mode | part | ms |", "|---|---|---|---|"]
    for b in batches:
        for precision, params in by_precision.items():
            for part, ms in breakdown(cfg, params, b, g, precision, args.reps).items():
                lines.append(f"| {b} | {precision} | {part} | {ms:.2f} |")
                print(lines[-1], flush=True)
    report(lines, args.write)


if __name__ == "__main__":
    main()
