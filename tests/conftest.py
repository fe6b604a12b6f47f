"""Shared test setup (this process is the suite's entry point, so process-wide JAX settings
belong here; subprocesses started by tests inherit them through the environment):

* float32 products at the highest matmul precision (the parity tests' premise), set in the
  environment so that subprocesses compile the same programs;
* ``JAX_DISABLE_MOST_OPTIMIZATIONS=1``: XLA skips its LLVM optimisation (backend level 0)
  but keeps the HLO passes, so programs compute the same values and compile several times
  faster -- the suite's models are tiny and compiling, not running, is most of its time;
* ``XLA_FLAGS=--xla_cpu_use_fusion_emitters=false`` (added to the caller's flags): the CPU
  backend emits its fused loops with the older element-wise emitter, which compiles the
  suite's programs about twice as fast; its results can differ from the default emitter's
  in the last bits of float32 (one ulp where measured), and every process of the run
  (workers, subprocesses) uses the same emitter, so programs compared bit for bit are
  compiled alike;
* one persistent compilation cache for the whole session (``JAX_COMPILATION_CACHE_DIR``, and
  ``SINGREF6D_JAX_CACHE`` for the CLI's own cache), a fresh folder removed at exit, holding
  every program however fast it compiled: a worker or a subprocess (CLI, demo, training
  script) compiles what another process already compiled only once, and the tests never
  read or write the user's ``~/.cache``.

Set ``SINGREF6D_TEST_OPTIMIZE=1`` to run the suite with XLA's full optimisation and default
emitters instead.

Work is shared between the two worker processes (pytest-xdist ``--dist loadgroup``) one
group of test files at a time: each file is a group of its own (its module fixtures are
built once), except the files of :data:`SHARED_PROGRAMS`, which compile the same programs
and run in one process, so that each of those is traced, lowered and compiled once (the
persistent cache saves only the compile, and only once another process has finished it).
"""
import atexit
import os
import shutil
import tempfile

import pytest

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
# through the environment, so that a subprocess (CLI, demo) lowers the same programs as this
# process and the two share the compilation cache
os.environ.setdefault("JAX_DEFAULT_MATMUL_PRECISION", "highest")
if os.environ.get("SINGREF6D_TEST_OPTIMIZE", "0") != "1":
    os.environ.setdefault("JAX_DISABLE_MOST_OPTIMIZATIONS", "1")
    _flags = os.environ.get("XLA_FLAGS", "")
    if "xla_cpu_use_fusion_emitters" not in _flags:
        os.environ["XLA_FLAGS"] = (_flags + " --xla_cpu_use_fusion_emitters=false").strip()
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _cache = tempfile.mkdtemp(prefix="singref6d-test-xla-")
    atexit.register(shutil.rmtree, _cache, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _cache
    os.environ["SINGREF6D_JAX_CACHE"] = _cache
    # every program, the small ones too: the two workers and the subprocesses compile many
    # of the same small programs (eager operations, the tiny models), and reading one back
    # is cheaper than compiling it again (the suite: 257 s against 310 s with a 0.5 s floor)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import jax  # noqa: E402

jax.config.update("jax_default_matmul_precision", "highest")


@pytest.fixture(scope="session", autouse=True)
def _torch_one_thread():
    """The PyTorch references run on one thread: the suite runs one worker process per core,
    and a second torch thread there mostly spins (several times the CPU time of the same
    forward pass)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def conversions(monkeypatch):
    """The files :func:`singref6d_jax.weights.convert_file` is asked to convert during the
    test (its first argument, in call order; the real converter still runs): a named
    checkpoint is converted once into the cache, then read from it (tests/test_weights.py,
    tests/test_weights_pointdsc.py)."""
    from singref6d_jax import weights as W

    calls = []
    real = W.convert_file

    def counting(*a, **k):
        calls.append(a[0])
        return real(*a, **k)

    monkeypatch.setattr(W, "convert_file", counting)
    return calls


# test file -> group: files that run the same compiled programs. "pose-256": the default
# pose stage (dense verification, its local search and pattern search) of one pair on
# 256 x 256 crops with SIFT's 1024 match slots, the most expensive program of the suite
# (~25 CPU-seconds to trace, lower and compile here), which the demo, the CLI's single
# pairs, the evaluation command at batch 1 and the quickstart notebook (a subprocess, last:
# it loads the program from the persistent cache) all run.
SHARED_PROGRAMS = {name: "pose-256" for name in
                   ("test_cli.py", "test_demo.py", "test_evaluate.py", "test_notebook.py")}


def pytest_collection_modifyitems(config, items):
    for item in items:
        name = item.path.name
        item.add_marker(pytest.mark.xdist_group(SHARED_PROGRAMS.get(name, name)))
