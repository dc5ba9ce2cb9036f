"""Test-session settings: an opt-in persistent XLA compilation cache (``JAXNAV_TEST_CACHE=DIR``).

The cache is off by default. jaxlib 0.10's CPU ``executable.serialize()`` segfaults now and then
while writing the entry of a large program: it killed a worker in three full runs out of five on a
collection tick. A worker of a later CI run died of a native fault (no Python error) in the task
tests, after their 220-tick rollout had been compiled, written to the cache and run. A warm cache
writes nothing, which hid the crashes on a development machine; a fresh CI machine writes every
entry, and xdist cannot rerun a crashed test under ``--dist loadfile`` (``worksteal``, which can,
ran the suite about twice as slowly). The cache is not the only cause: with it off, a clean-clone
run on 2026-12-25 lost a worker to a segfault inside XLA's CPU compile of that rollout
(``backend_compile_and_load``, ``test_expert_episodes_nan_action_and_auto_reset``). With ``JAXNAV_TEST_CACHE`` set, the tests that start
subprocesses pass the cache on to them.
"""
import os
import subprocess
import sys

import jax
import pytest

if os.environ.get("JAXNAV_TEST_CACHE"):
    jax.config.update("jax_compilation_cache_dir", os.environ["JAXNAV_TEST_CACHE"])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


LOCK_HOLDER = """
import sys, time
from jaxnav.fileio import directory_lock
with directory_lock(sys.argv[1]):
    print("held", flush=True)
    time.sleep(120)
"""


@pytest.fixture
def lock_holder():
    """``lock_holder(directory)``: a separate process that holds the directory's lock until killed."""
    procs = []

    def hold(directory) -> subprocess.Popen:
        proc = subprocess.Popen([sys.executable, "-c", LOCK_HOLDER, str(directory)], stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "held"
        procs.append(proc)
        return proc

    yield hold
    for proc in procs:
        proc.kill()
        proc.wait()
