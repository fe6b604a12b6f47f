"""Shared test setup (this process is the suite's entry point, so process-wide JAX settings
belong here; subprocesses started by tests inherit them through the environment):

* float32 products at the highest matmul precision (the parity tests' premise), set in the
  environment so that subprocesses compile the same programs;
* ``JAX_DISABLE_MOST_OPTIMIZATIONS=1``: XLA skips its LLVM optimisation (backend level 0)
  but keeps the HLO passes, so programs compute the same values and compile several times
  faster -- the suite's models are tiny and compiling, not running, is most of its time;
* one persistent compilation cache for the whole session (``JAX_COMPILATION_CACHE_DIR``, and
  ``SINGREF6D_JAX_CACHE`` for the CLI's own cache), a fresh folder removed at exit: a
  subprocess (CLI, demo, training script) compiles what an earlier one already compiled
  only once, and the tests never read or write the user's ``~/.cache``.

Set ``SINGREF6D_TEST_OPTIMIZE=1`` to run the suite with XLA's full optimisation instead.
"""
import atexit
import os
import shutil
import tempfile

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# through the environment, so that a subprocess (CLI, demo) lowers the same programs as this
# process and the two share the compilation cache
os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
if os.environ.get("SINGREF6D_TEST_OPTIMIZE", "0") != "1":
    os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="singref6d-test-xla-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ["SINGREF6D_JAX_CACHE"] = _cache
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import jax  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")
