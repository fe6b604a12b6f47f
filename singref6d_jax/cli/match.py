"""``singref6d match``: the matches between a query and a reference image (SIFT, or LoFTR
with ``--loftr-weights``) inside the masks, as ``.npz`` and a PNG."""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from singref6d_jax.cli.common import read_depth, read_mask, read_rgb

MATCH_EPILOG = """\
Writes OUT/matches.npz (kpts0, kpts1 [N, 2] pixels (u, v), score, valid [N]) and
OUT/matches.png.

examples:
  singref6d match q.png r.png --query-mask qm.png --ref-mask rm.png          # SIFT
  singref6d match q.png r.png --query-mask qm.png --ref-mask rm.png \\
      --loftr-weights loftr-outdoor --query-depth qd.png --ref-depth rd.png
"""


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``match`` subcommand's parser, added to ``sub``."""
    fmt = argparse.RawDescriptionHelpFormatter
    p = sub.add_parser("match", help="matches between two images", formatter_class=fmt,
                       description="Matches between a query and a reference image (SIFT, or "
                                   "LoFTR with --loftr-weights), inside the masks.",
                       epilog=MATCH_EPILOG)
    p.add_argument("query", help="query RGB image")
    p.add_argument("ref", help="reference RGB image")
    for f, what in (("query_mask", "query mask PNG (default: the whole image)"),
                    ("ref_mask", "reference mask PNG (default: the whole image)"),
                    ("query_depth", "query depth (.npy metres or 16-bit PNG), for "
                                    "depth-aware LoFTR"),
                    ("ref_depth", "reference depth, as --query-depth")):
        p.add_argument("--" + f.replace("_", "-"), dest=f, default=None, metavar="FILE",
                       help=what)
    p.add_argument("--loftr-weights", default=None, metavar="WEIGHTS",
                   help="LoFTR weights: .npz, official .ckpt, registry name (e.g. "
                        "loftr-outdoor) or hf://...; default: SIFT")
    p.add_argument("--depth-scale", type=float, default=0.001, metavar="M_PER_UNIT",
                   help="metres per unit of 16-bit depth PNGs (default 0.001 = millimetres)")
    p.add_argument("--out", default="outputs/match", metavar="DIR",
                   help="output folder (default outputs/match)")
    return p


def run(args) -> int:
    """``singref6d match``: writes ``OUT/matches.npz`` and ``OUT/matches.png``."""
    import matplotlib.figure

    from singref6d_jax.viz import draw_matches

    q, r = read_rgb(args.query), read_rgb(args.ref)
    mq = read_mask(args.query_mask, q.shape[:2]) if args.query_mask else np.ones(q.shape[:2], bool)
    mr = read_mask(args.ref_mask, r.shape[:2]) if args.ref_mask else np.ones(r.shape[:2], bool)
    if args.loftr_weights:
        from singref6d_jax.models.loftr import loftr

        from singref6d_jax.weights import resolve_weights

        params, cfg = loftr.load(resolve_weights(args.loftr_weights, "loftr"))
        if cfg.depth_fusion != "none":
            if not (args.query_depth and args.ref_depth):
                raise ValueError("match: depth-aware LoFTR needs --query-depth and --ref-depth "
                                 "(or convert the weights with plain fusion)")
            d0 = read_depth(args.query_depth, q.shape[:2], args.depth_scale)[None]
            d1 = read_depth(args.ref_depth, r.shape[:2], args.depth_scale)[None]
        else:
            d0 = d1 = None
        m = loftr.match(params, cfg, q[None], r[None], mq[None], mr[None], d0, d1,
                        convert_rgb=True)
        m = type(m)(*(np.asarray(a[0]) for a in m))
        name = "loftr"
    else:
        from singref6d_jax.matching.sift import sift_match

        m = sift_match(q, r, mq, mr)
        name = "sift"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "matches.npz", kpts0=np.asarray(m.kpts0), kpts1=np.asarray(m.kpts1),
             score=np.asarray(m.score), valid=np.asarray(m.valid))
    fig = matplotlib.figure.Figure(figsize=(12, 5))
    draw_matches(fig.add_subplot(1, 1, 1), q, r, np.asarray(m.kpts0), np.asarray(m.kpts1),
                 np.asarray(m.valid), title=f"{int(np.sum(m.valid))} {name} matches")
    fig.tight_layout()
    fig.savefig(out / "matches.png", dpi=90)
    print(f"{int(np.sum(m.valid))} {name} matches; wrote {out / 'matches.npz'} and "
          f"{out / 'matches.png'}")
    return 0
