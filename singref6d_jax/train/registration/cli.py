"""The command line of PointDSC training (``scripts/train_pointdsc.py``).

``--make-data`` renders a correspondence set (``--train-pairs``, ``--val-pairs``; written to
``--data`` or ``OUT/data.npz``; ``--epochs 0``: nothing else), ``--data NPZ`` trains on a
saved one; ``--smoke`` is a tiny
run with no prepared data (a few small pairs, a 2-layer model, 4 steps; seconds).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path
from typing import Sequence

from singref6d_jax.models.pointdsc import PointDSCConfig
from singref6d_jax.train.registration.config import RegistrationTrainConfig
from singref6d_jax.train.registration.data import (TRAIN_SEED, VAL_SEED, AugmentConfig,
                                                   CorrespondenceConfig, load_dataset,
                                                   make_dataset, save_dataset)
from singref6d_jax.train.registration.loop import run

__all__ = ["build_parser", "main"]


def _floats(text: str) -> tuple:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"got {text!r}, expected numbers joined by commas") \
            from None


def _hw(text: str) -> tuple:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"got {text!r}, expected HxW, e.g. 480x640") from None
    return h, w


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="train_pointdsc.py",
        description="Train PointDSC (JAX/optax) on correspondence sets of synthetic scenes "
                    "(singref6d_jax.train.registration).")
    src = p.add_argument_group("data")
    src.add_argument("--data", help="correspondence set .npz to train on (with --make-data: "
                                    "where to write it; default OUT/data.npz)")
    src.add_argument("--make-data", action="store_true", help="render the set first")
    src.add_argument("--train-pairs", type=int, default=1500)
    src.add_argument("--val-pairs", type=int, default=200)
    src.add_argument("--train-seed", type=int, default=TRAIN_SEED)
    src.add_argument("--val-seed", type=int, default=VAL_SEED)
    src.add_argument("--workers", type=int, default=2, help="rendering processes")
    src.add_argument("--hw", type=_hw, default=(480, 640), help="frame size HxW")
    src.add_argument("--num-slots", type=int, default=256)
    src.add_argument("--crop-size", type=int, default=256)
    src.add_argument("--sift-ratios", type=_floats, default=(0.8, 0.9, 1.0))
    src.add_argument("--noisy-fraction", type=float, default=0.5)
    src.add_argument("--depth-noise", default="mild")
    src.add_argument("--min-matches", type=int, default=10)
    tr = p.add_argument_group("training")
    tr.add_argument("--out", help="output directory (default runs/pointdsc; --smoke: a "
                                  "temporary one)")
    tr.add_argument("--epochs", type=int, default=50, help="0 with --make-data: only make "
                                                           "the data")
    tr.add_argument("--steps", type=int, default=0, help="stop after this many steps (0: all "
                                                         "epochs)")
    tr.add_argument("--batch", type=int, default=16)
    tr.add_argument("--lr", type=float, default=1e-4)
    tr.add_argument("--weight-decay", type=float, default=1e-6)
    tr.add_argument("--lr-gamma", type=float, default=0.99)
    tr.add_argument("--balanced", action="store_true")
    tr.add_argument("--w-transformation", type=float, default=0.0)
    tr.add_argument("--outlier-fraction", type=float, default=0.0)
    tr.add_argument("--no-augment", action="store_true")
    tr.add_argument("--layers", type=int, default=12)
    tr.add_argument("--channels", type=int, default=128)
    tr.add_argument("--k", type=int, default=40)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--log-every", type=int, default=10)
    tr.add_argument("--eval-every", type=int, default=1)
    tr.add_argument("--resume", action=argparse.BooleanOptionalAction, default=True)
    tr.add_argument("--progress", action="store_true")
    tr.add_argument("--smoke", action="store_true", help="tiny run without prepared data")
    return p


def main(argv: Sequence[str] | None = None) -> dict:
    """Parse ``argv``, make or load the data, :func:`~singref6d_jax.train.registration.loop.
    run`; prints and returns the summary."""
    a = build_parser().parse_args(argv)
    if a.smoke:
        out = Path(a.out or tempfile.mkdtemp(prefix="pointdsc-smoke-"))
        ccfg = CorrespondenceConfig(num_slots=64, hw=(240, 320), crop_size=128,
                                    min_matches=3)
        data = make_dataset(6, 3, ccfg, train_seed=a.train_seed, val_seed=a.val_seed,
                            workers=1)
        model = PointDSCConfig(num_layers=2, num_channels=16, k=8)
        cfg = RegistrationTrainConfig(model=model, batch_size=2, epochs=2, max_steps=4,
                                      out_dir=str(out), resume=a.resume, log_every=2,
                                      seed=a.seed)
    else:
        out = Path(a.out or "runs/pointdsc")
        if a.make_data:
            ccfg = CorrespondenceConfig(num_slots=a.num_slots, hw=a.hw, crop_size=a.crop_size,
                                        sift_ratios=a.sift_ratios,
                                        noisy_fraction=a.noisy_fraction,
                                        depth_noise=a.depth_noise, min_matches=a.min_matches)
            data = make_dataset(a.train_pairs, a.val_pairs, ccfg, train_seed=a.train_seed,
                                val_seed=a.val_seed, workers=a.workers, progress=a.progress)
            path = save_dataset(a.data or out / "data.npz", data)
            print(f"wrote {path}: {json.dumps(data['meta']['stats'])}", flush=True)
            if a.epochs == 0:
                return {"data": str(path), "stats": data["meta"]["stats"]}
        elif a.data:
            data = load_dataset(a.data)
        else:
            raise SystemExit("train_pointdsc.py: give --data NPZ, --make-data or --smoke")
        aug = AugmentConfig.none() if a.no_augment else AugmentConfig(
            outlier_fraction=a.outlier_fraction)
        model = PointDSCConfig(num_layers=a.layers, num_channels=a.channels, k=a.k)
        cfg = RegistrationTrainConfig(
            model=model, augment=aug, batch_size=a.batch, epochs=a.epochs, max_steps=a.steps,
            lr=a.lr, weight_decay=a.weight_decay, lr_gamma=a.lr_gamma, balanced=a.balanced,
            w_transformation=a.w_transformation, seed=a.seed, out_dir=str(out),
            resume=a.resume, log_every=a.log_every, eval_every=a.eval_every,
            progress=a.progress)
    res = run(cfg, data)
    print(json.dumps({k: v for k, v in res.summary.items() if k != "data_meta"}, indent=2,
                     sort_keys=True))
    return res.summary
