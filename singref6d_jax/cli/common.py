"""What the ``singref6d`` subcommands share: JAX's persistent compilation cache, the image /
mask / depth readers, the weight (and registration) options and the pipeline they load,
and a parser's subcommands."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
from pathlib import Path

import numpy as np

from singref6d_jax.registration import add_registration_args as _add_registration_args
from singref6d_jax.registration import registration_from_args as _registration

__all__ = ["read_rgb", "read_mask", "read_depth"]


def _enable_compilation_cache():
    """JAX's persistent compilation cache, so repeated CLI runs don't recompile: in
    ``SINGREF6D_JAX_CACHE`` (default ``~/.cache/singref6d_jax/xla``), programs that compile in
    0.5 s or more unless ``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`` says otherwise."""
    import jax

    path = os.environ.get("SINGREF6D_JAX_CACHE", os.path.expanduser("~/.cache/singref6d_jax/xla"))
    try:
        jax.config.update("jax_compilation_cache_dir", path)
        if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    except Exception as e:  # an old jax without the option: run uncached
        print(f"note: persistent compilation cache unavailable ({e})", file=sys.stderr)


def _existing(path, what: str) -> Path:
    """``path`` as a ``Path``; ``FileNotFoundError("<what> not found: <path>")`` if it does
    not exist."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{what} not found: {p}")
    return p


def read_rgb(path) -> np.ndarray:
    """uint8 RGB ``[H, W, 3]`` from an image file."""
    import cv2

    p = _existing(path, "image")
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{p}: could not be decoded as an image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_mask(path, hw) -> np.ndarray:
    """bool ``[H, W]`` from a mask PNG (non-zero = object)."""
    import cv2

    p = _existing(path, "mask")
    m = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise ValueError(f"{p}: could not be decoded as an image")
    if m.ndim == 3:
        m = m.max(axis=-1)
    if m.shape != tuple(hw):
        raise ValueError(f"{p}: got mask shape {m.shape}, expected {tuple(hw)} (the image's)")
    return m > 0


def read_depth(path, hw, depth_scale: float = 0.001) -> np.ndarray:
    """float32 metres ``[H, W]`` from ``.npy`` (metres) or a 16-bit PNG (``value * depth_scale``
    metres; 0.001 for millimetres)."""
    import cv2

    p = _existing(path, "depth")
    if p.suffix == ".npy":
        d = np.load(p, allow_pickle=False).astype(np.float32)
    else:
        raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise ValueError(f"{p}: could not be decoded as an image")
        d = raw.astype(np.float32) * depth_scale
    if d.shape != tuple(hw):
        raise ValueError(f"{p}: got depth shape {d.shape}, expected {tuple(hw)} (the image's)")
    return d


def _add_weight_args(p, depth_scale: bool = True, registration: bool = True):
    p.add_argument("--depth-weights", default=None, metavar="WEIGHTS",
                   help="Depth-Anything-V2 weights for the learned depth: a converted .npz, an "
                        "official .pth/.safetensors (converted once into the cache), a name "
                        "from 'singref6d weights list' (e.g. dav2-metric-hypersim-vits) or "
                        "hf://owner/repo/file[@rev]; without it the given depth files are "
                        "used (oracle depth)")
    p.add_argument("--scaler-ckpt", default=None, metavar="SCALER",
                   help="trained token scalers: the scaler.npz written by scripts/train.py or "
                        "its run directory (needs --depth-weights; default: untrained "
                        "scalers, i.e. plain DAv2)")
    p.add_argument("--loftr-weights", default=None, metavar="WEIGHTS",
                   help="LoFTR weights, in the same forms (e.g. loftr-outdoor); default: SIFT "
                        "matching")
    if registration:
        _add_registration_args(p)
    p.add_argument("--depth-prior", action="store_true",
                   help="refine the learned depth with the given raw depth files")
    p.add_argument("--precision", default="auto", choices=("auto", "float32", "bfloat16"),
                   help="compute dtype of the learned networks (DAv2, token scalers, LoFTR): "
                        "auto (default: bfloat16 mixed precision where the hardware has native "
                        "bf16 -- GPUs, AMX / AVX512-BF16 CPUs -- float32 elsewhere), float32 "
                        "or bfloat16; geometry and pose are float32 always")
    if depth_scale:
        p.add_argument("--depth-scale", type=float, default=None, metavar="M_PER_UNIT",
                       help="metres per unit of 16-bit depth PNGs (default: a BOP camera's "
                            "depth_scale / 1000, else 0.001 = millimetres); .npy depth is "
                            "metres")


def _pipeline(args):
    from singref6d_jax.params import load_params

    reg = _registration(args)
    params, config = load_params(args.depth_weights, args.scaler_ckpt, args.loftr_weights,
                                 pointdsc_weights=getattr(args, "pointdsc_weights", None)
                                 if reg == "pointdsc" else None,
                                 depth_prior=args.depth_prior)
    config = config.replace(precision=args.precision)
    if getattr(args, "depth_error", None) is not None:
        config = config.replace(depth_error=args.depth_error)
    tilt = getattr(args, "sift_affine_tilt", None)
    if tilt is not None and config.matcher == "sift":     # pose.run: not with LoFTR
        config = config.replace(sift=dataclasses.replace(config.sift, affine_tilt=tilt))
    return params, config


def _subparsers(p: argparse.ArgumentParser) -> dict:
    """``{name: parser}`` of ``p``'s subcommands."""
    out = {}
    for act in p._actions:
        if isinstance(act, argparse._SubParsersAction):
            out.update(act.choices)
    return out
