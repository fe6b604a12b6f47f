"""Command line: ``python -m singref6d_jax {pose,depth,match,demo,weights}`` (also ``singref6d``).

* ``pose``: query + reference images, their mask PNGs and the cameras (``--camera``: our
  pair JSON with ``K_query``, ``K_ref`` 3x3 and ``T_ref`` 4x4 metres, or a BOP
  ``scene_camera.json`` entry / whole file; ``--ref-pose``: a BOP ``scene_gt.json`` entry /
  list / whole file (mm) or a 4x4 in metres; :data:`CAMERA_HELP`) -> a JSON with
  ``T_query`` (metres), ``R``/``t`` in BOP units (mm), ``valid``, ``status`` (why a pose is
  invalid, :mod:`singref6d_jax.status`), ``confidence``/``score``, counts, ids and timings;
  ``--out-csv`` BOP results rows, ``--viz`` a figure; ``--list FILE`` runs many pairs (a
  JSON list or JSON-lines file of objects with the flags' names) with a progress bar.
* ``depth``: an image -> ``.npy`` (metres) + a colour PNG with a scale bar.
* ``match``: an image pair -> ``.npz`` (the padded matches) + a PNG of the matches.
* ``demo``: the synthetic demo.
* ``weights``: ``list`` the named pretrained checkpoints, ``fetch NAME...`` (download +
  convert into the cache, prints the paths), ``convert FILE [--kind K] [--out OUT.npz]``
  (:mod:`singref6d_jax.weights`).

``--depth-weights`` / ``--loftr-weights`` take a converted ``.npz``, an official file
(converted once into the cache), a registry name (``weights list``) or
``hf://owner/repo/file[@rev]``. Without ``--depth-weights`` the pipeline needs depth files (oracle depth); without
``--loftr-weights`` it matches with SIFT. ``pose`` / ``demo`` ``--pointdsc-weights`` (the
same forms, e.g. ``pointdsc-3dmatch``) registers the matches with PointDSC
(``--registration pointdsc``, implied by the weights; default ``ransac``). JAX's persistent compilation cache is enabled,
so repeated runs do not recompile.
"""

from __future__ import annotations

import argparse
import sys

from singref6d_jax.cli import demo, depth, match, pose, weights
# the underscored names too stay importable from here, as before the split (tests use them;
# main looks up _enable_compilation_cache and _pipeline here at each call)
from singref6d_jax.cli.common import (_enable_compilation_cache, _pipeline, _subparsers,
                                      read_depth, read_mask, read_rgb)
from singref6d_jax.cli.inputs import (CAMERA_HELP, _read_camera, read_camera,
                                      read_models_info_box, read_ref_pose)

__all__ = ["main", "build_parser", "read_rgb", "read_mask", "read_depth", "read_camera",
           "read_ref_pose", "read_models_info_box", "CAMERA_HELP"]

# one module per subcommand (add_parser, run), in the order of the parser's COMMAND list;
# the readers and options they share are in cli.common, the pose inputs in cli.inputs
COMMANDS = {"pose": pose, "depth": depth, "match": match, "demo": demo, "weights": weights}


def build_parser() -> argparse.ArgumentParser:
    """The ``singref6d`` argument parser (every option documented; examples in each
    subcommand's ``--help``)."""
    fmt = argparse.RawDescriptionHelpFormatter
    ap = argparse.ArgumentParser(prog="singref6d", description=__doc__.split("\n\n")[0],
                                 formatter_class=fmt,
                                 epilog="run 'singref6d COMMAND --help' for a command's "
                                        "options and examples")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND",
                            help="pose, depth, match, demo or weights")
    for command in COMMANDS.values():
        command.add_parser(sub)
    return ap


def main(argv=None) -> int:
    """Run ``singref6d`` with ``argv`` (default ``sys.argv[1:]``); returns the exit status (2
    and the error on stderr for a bad input). The compilation cache and the weights are set
    up through this module's ``_enable_compilation_cache`` and ``_pipeline``, looked up at
    each call (so that they can be replaced here, as the tests do)."""
    args = build_parser().parse_args(argv)
    if args.cmd == "weights":
        return weights.run(args)
    try:
        if args.cmd == "pose":              # JAX and its cache once the inputs are checked
            return pose.run(args, enable_cache=_enable_compilation_cache,
                            load_pipeline=_pipeline)
        _enable_compilation_cache()
        if args.cmd == "depth":
            return depth.run(args, load_pipeline=_pipeline)
        return COMMANDS[args.cmd].run(args)
    except (ValueError, FileNotFoundError) as e:
        print(f"singref6d {args.cmd}: error: {e}", file=sys.stderr)
        return 2
