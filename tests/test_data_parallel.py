"""One update on 4 simulated CPU devices matches the single-device update.

The update runs in a subprocess, since the device count is fixed when JAX starts. Both
runs use the same data, the same params and the linear-step config of test_update (so the
params reflect the gradient itself, not Adam's sign); tolerance: 1e-6 absolute on params
that move by ~1e-2, the gradient norm to 1e-5 relative. The 4-device run shards the
minibatch's 8 groups 2 per device and all-reduces the gradient. The KL penalty is on, so
the reference policy's path runs too; the batches go through `shard_batches` (one process).
"""
import os
import subprocess
import sys
from pathlib import Path

import jax

TESTS = Path(__file__).resolve().parent

SCRIPT = """
import dataclasses
import jax
import numpy as np
from test_update import CFG, GCFG, decoder_params, make_groups, stack, two_epochs
from jaxnav import update

assert jax.device_count() == 4, jax.devices()
cfg = dataclasses.replace(GCFG, kl_beta=0.1)
params = decoder_params(CFG, jax.random.key(0))
_, groups = make_groups(CFG, params, 16, 4)
batches = stack(groups, two_epochs()[:1])
out = {}
for n in (4, 1):
    mesh = update.data_mesh(jax.devices()[:n])
    fn = update.make_update(CFG, cfg, update.UpdateConfig(micro_groups=4), mesh)
    state = update.create_train_state(params, cfg, mesh=mesh)
    placed = update.shard_batches(batches, mesh)
    assert len(placed["chain_x"].sharding.device_set) == n
    state, metrics = fn(state, placed, jax.random.key(0))
    out[n] = jax.device_get((state.trainable, metrics))
(p4, m4), (p1, m1) = out[4], out[1]
assert m4["finite"].all() and abs(m4["kl_ref"][0]) < 1e-6, m4
np.testing.assert_allclose(m4["grad_norm"], m1["grad_norm"], rtol=1e-5)
np.testing.assert_allclose(m4["loss"], m1["loss"], rtol=0, atol=1e-5)
jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=0, atol=1e-6), p4, p1)
moved = max(np.abs(a - b).max() for a, b in zip(jax.tree.leaves(p1), jax.tree.leaves(
    update.create_train_state(params, cfg).trainable)))
assert moved > 1e-3, moved
print("OK")
"""


def test_four_devices_match_one():
    root = TESTS.parent
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([str(TESTS), str(root), os.environ.get("PYTHONPATH", "")]))
    cache = jax.config.jax_compilation_cache_dir
    if cache:  # conftest's opt-in persistent compilation cache, shared with the subprocess
        env |= {"JAX_COMPILATION_CACHE_DIR": cache, "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0.5"}
    run = subprocess.run([sys.executable, "-c", SCRIPT], env=env, cwd=root, capture_output=True, text=True,
                         timeout=300)
    assert run.returncode == 0 and run.stdout.strip().endswith("OK"), run.stdout + run.stderr
