"""``singref6d depth``: the metric depth of one image with the learned depth model, as
``.npy`` (metres) and a colour PNG with a scale bar."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from singref6d_jax.cli.common import _add_weight_args, _pipeline, read_rgb

DEPTH_EPILOG = """\
Writes OUT/STEM_depth.npy (float32 metres) and OUT/STEM_depth.png (colour map + scale bar).

examples:
  singref6d depth image.png --depth-weights dav2-metric-hypersim-vits
  singref6d depth image.png --depth-weights dav2_vits.npz --scaler-ckpt runs/tyol --out out/
"""


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``depth`` subcommand's parser, added to ``sub``."""
    fmt = argparse.RawDescriptionHelpFormatter
    p = sub.add_parser("depth", help="metric depth of an image", formatter_class=fmt,
                       description="Metric depth (metres) of one image with the learned "
                                   "depth model.", epilog=DEPTH_EPILOG)
    p.add_argument("image", help="RGB image file")
    p.add_argument("--out", default="outputs/depth", metavar="DIR",
                   help="output folder (default outputs/depth)")
    _add_weight_args(p, depth_scale=False, registration=False)
    return p


def run(args, load_pipeline=_pipeline) -> int:
    """``singref6d depth``: writes ``OUT/STEM_depth.npy`` and ``OUT/STEM_depth.png``
    (``load_pipeline(args)`` loads the weights; :func:`singref6d_jax.cli.main` passes its
    module's)."""
    from singref6d_jax.models import singref_depth as sd
    from singref6d_jax.viz import save_depth_png

    params, config = load_pipeline(args)
    if config.depth != "learned":
        raise ValueError("depth: --depth-weights is required (a converted DAv2 .npz)")
    rgb = read_rgb(args.image)
    depth = np.asarray(sd.predict_depth({"depth": params["depth"], "scaler": params["scaler"]},
                                        config.depth_model, rgb))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = Path(args.image).stem
    np.save(out / f"{stem}_depth.npy", depth.astype(np.float32))
    save_depth_png(out / f"{stem}_depth.png", depth, f"{stem}: predicted depth")
    print(f"depth {depth.min():.3f}..{depth.max():.3f} m; wrote {out / (stem + '_depth.npy')} "
          f"and {out / (stem + '_depth.png')}")
    return 0
