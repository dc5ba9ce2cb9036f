"""Test-session settings: a persistent XLA compilation cache shared by the tests.

Several tests build the same jitted programs again (new closures over the same config);
the cache turns their recompilation into a lookup. (Writing an entry once crashed a worker
inside jaxlib; pyproject's ``--reruns 1 --only-rerun crashed`` gives such a test one more run in a
fresh worker.)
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
