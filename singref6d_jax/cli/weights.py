"""``singref6d weights``: ``list``, ``fetch`` and ``convert`` the named pretrained
checkpoints (:mod:`singref6d_jax.weights`), with the examples and help texts the command line
adds to them."""

from __future__ import annotations

import argparse
import sys

from singref6d_jax.cli.common import _subparsers

WEIGHTS_EPILOG = """\
examples:
  singref6d weights list
  singref6d weights fetch dav2-metric-hypersim-vits loftr-outdoor
  singref6d weights convert depth_anything_v2_metric_hypersim_vits.pth
  singref6d weights convert loftr_outdoor.ckpt --kind loftr --out loftr_outdoor.npz
"""

# help texts for the weights subcommands' arguments that singref6d_jax.weights leaves
# without one (filled in here, keyed by (subcommand, dest))
_WEIGHTS_HELP = {
    ("convert", "file"): "official checkpoint file (.pth, .pt, .ckpt, .safetensors, .bin)",
}


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``weights`` subcommand's parser (subcommands:
    :func:`singref6d_jax.weights.add_weights_args`), added to ``sub``."""
    from singref6d_jax.weights import add_weights_args

    fmt = argparse.RawDescriptionHelpFormatter
    w = sub.add_parser("weights", help="named pretrained checkpoints: list, fetch, convert",
                       formatter_class=fmt, epilog=WEIGHTS_EPILOG)
    add_weights_args(w)
    for act in w._actions:
        if isinstance(act, argparse._SubParsersAction) and act.help is None:
            act.help = "list, fetch or convert"
    for name, sp in _subparsers(w).items():
        sp.formatter_class = fmt
        sp.epilog = sp.epilog or WEIGHTS_EPILOG
        for act in sp._actions:
            if act.help is None and (name, act.dest) in _WEIGHTS_HELP:
                act.help = _WEIGHTS_HELP[(name, act.dest)]
    return w


def run(args) -> int:
    """``singref6d weights ...``: :func:`singref6d_jax.weights.run_weights_args`; a bad
    name or file exits with status 2 and the error."""
    from singref6d_jax.weights import run_weights_args

    try:
        return run_weights_args(args)
    except (ValueError, OSError) as e:
        print(f"singref6d weights: error: {e}", file=sys.stderr)
        return 2
