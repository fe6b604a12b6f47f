"""The command-line entry point of fine-tuning (``scripts/train.py``) and the process-wide
JAX settings it applies before :func:`~singref6d_jax.train.loop.run`."""

from __future__ import annotations

import json
import os
from typing import Sequence

import jax

from singref6d_jax.sharding import initialize_distributed
from singref6d_jax.train.config import RuntimeConfig, parse_args
from singref6d_jax.train.loop import run

__all__ = ["setup_process", "main"]


def setup_process(runtime: RuntimeConfig) -> None:
    """Apply the process-wide settings of ``runtime`` once, at the start of a process:
    ``jax.distributed.initialize`` when ``runtime.distributed`` (coordinator, process count
    and id from ``runtime``, auto-detected where ""/0/-1), and JAX's persistent
    compilation cache directory when ``runtime.compile_cache`` is set. Entry points call it;
    :func:`~singref6d_jax.train.loop.run` does not."""
    if not isinstance(runtime, RuntimeConfig):
        raise ValueError(f"runtime: got {type(runtime).__name__}, expected RuntimeConfig")
    if runtime.distributed:
        initialize_distributed(runtime.coordinator_address, runtime.num_processes,
                               runtime.process_id)
    if runtime.compile_cache:
        jax.config.update("jax_compilation_cache_dir", os.fspath(runtime.compile_cache))


def main(argv: Sequence[str] | None = None) -> dict:
    """Parse flags (:func:`~singref6d_jax.train.config.parse_args`), :func:`setup_process`,
    :func:`~singref6d_jax.train.loop.run`; print the summary as JSON (main process) and
    return it."""
    cfg = parse_args(argv)
    setup_process(cfg.runtime)
    res = run(cfg)
    if jax.process_index() == 0:
        print(json.dumps(res.summary, indent=2, sort_keys=True))
    return res.summary
