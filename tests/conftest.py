"""Test-session settings: small CPU programs, and a persistent XLA cache shared by tests.

MJX models take tens of seconds to compile on a 2-core CPU; the persistent compilation cache
lets a resumed run (a new trainer, the same program) reuse what the first run compiled.
"""

import os
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

import jax  # noqa: E402

_cache = os.environ.get("RME_JAX_TEST_CACHE", os.path.join(tempfile.gettempdir(), "rme_jax_xla_cache"))
jax.config.update("jax_compilation_cache_dir", _cache)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
