"""``singref6d demo``: the end-to-end demo on a synthetic pair (:mod:`singref6d_jax.demo`)."""

from __future__ import annotations

import argparse

DEMO_EPILOG = """\
Renders a synthetic textured object twice (reference, and the query rotated by --angle
about --axis), estimates the query pose and writes OUT/result.json and OUT/demo.png;
result.json names the depth, matcher and registration used ("registration": ransac, or
pointdsc with --pointdsc-weights, and "pointdsc_weights").

examples:
  singref6d demo
  singref6d demo --object mug --axis y --angle 45 --out outputs/mug
  singref6d demo --pointdsc-weights benchmarks/checkpoints/pointdsc_synthetic.npz
"""


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``demo`` subcommand's parser (options: :func:`singref6d_jax.demo.add_demo_args`),
    added to ``sub``."""
    from singref6d_jax.demo import add_demo_args

    fmt = argparse.RawDescriptionHelpFormatter
    p = sub.add_parser("demo", help="pose of a synthetic object pair",
                       description="The end-to-end demo on a synthetic pair.",
                       formatter_class=fmt, epilog=DEMO_EPILOG)
    add_demo_args(p)
    return p


def run(args) -> int:
    """``singref6d demo``: :func:`singref6d_jax.demo.run_demo_args`."""
    from singref6d_jax.demo import run_demo_args

    run_demo_args(args)
    return 0
