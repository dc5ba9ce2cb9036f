"""Test-session settings: a persistent XLA compilation cache shared by the tests.

Several tests build the same jitted programs again (new closures over the same config);
the cache turns their recompilation into a lookup.
"""
import os
import tempfile

import jax

jax.config.update("jax_compilation_cache_dir",
                  os.environ.get("JAXNAV_TEST_CACHE", os.path.join(tempfile.gettempdir(), "jaxnav-xla-cache")))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
