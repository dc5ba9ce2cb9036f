"""Test-session settings: a persistent XLA compilation cache shared by the tests.

Several tests build the same jitted programs again (new closures over the same config);
the cache turns their recompilation into a lookup. (jaxlib 0.10's CPU ``executable.serialize()``
segfaulted, in three full runs out of five, writing the entry of a collection tick that only
``test_a_collection_cut_short_by_max_ticks_says_so`` compiled; that test now runs another test's
program, so nothing it does writes an entry. xdist cannot rerun a crashed test under
``--dist loadfile``, and ``--dist worksteal``, which can, ran the suite about twice as slowly.)
"""
import os
import subprocess
import sys
import tempfile

import jax
import pytest

jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("JAXNAV_TEST_CACHE", os.path.join(tempfile.gettempdir(), "jaxnav-xla-cache")))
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
