"""Command line: ``python -m singref6d_jax {demo,...}`` (also the ``singref6d`` script)."""

from __future__ import annotations

import argparse
import sys

__all__ = ["main"]


def _enable_compilation_cache():
    """JAX's persistent compilation cache, so repeated CLI runs don't recompile."""
    import os

    import jax

    path = os.environ.get("SINGREF6D_JAX_CACHE", os.path.expanduser("~/.cache/singref6d_jax/xla"))
    try:
        jax.config.update("jax_compilation_cache_dir", path)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    except Exception as e:  # an old jax without the option: run uncached
        print(f"note: persistent compilation cache unavailable ({e})", file=sys.stderr)


def main(argv=None) -> int:
    from singref6d_jax.demo import add_demo_args, run_demo_args

    ap = argparse.ArgumentParser(prog="singref6d", description="SingRef6D-JAX command line")
    sub = ap.add_subparsers(dest="cmd", required=True)
    add_demo_args(sub.add_parser("demo", help="pose of a synthetic object pair"))
    args = ap.parse_args(argv)
    _enable_compilation_cache()
    if args.cmd == "demo":
        run_demo_args(args)
    return 0
