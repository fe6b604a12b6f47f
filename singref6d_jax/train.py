"""Token-scaler fine-tuning of SingRef6D's depth model (paper §3.2, appendix "Hyper-parameter
Setting" and "Details of Experimental Setup").

Only the token scalers and the dynamic scale layer are trained; the Depth-Anything-V2
encoder and DPT head are frozen. The trainer is model-agnostic: it is built from

* ``model_apply(params, rgb) -> depth``: ``params`` the full nested-dict tree, ``rgb``
  uint8 ``[B, H, W, 3]`` (RGB), ``depth`` float32 ``[B, H, W]`` metres at the input
  resolution (the model does its own preprocessing);
* ``loss_fn(pred, batch) -> (scalar, parts)`` (default: :func:`depth_loss_fn`, the paper's
  ``L_depth`` from :mod:`singref6d_jax.losses`);
* ``trainable_filter(path) -> bool`` on ``"/"``-joined parameter paths (default: the
  top-level ``"scaler"`` subtree, :func:`default_trainable`).

Frozen parameters
-----------------
The parameter tree is *partitioned* (:func:`partition_params`) into the trainable and the
frozen leaves. Only the trainable part enters ``jax.grad``, the optimizer (``optax.adamw``;
the frozen leaves never reach it, so its state holds moments for the scaler leaves only)
and the Orbax checkpoints; the frozen part is an argument of the jitted step that is never
written (it stays bit-identical) and is rebuilt at start-up from ``TrainConfig.weights``
(or from ``seed`` for random weights). This is the masking of the Flax transfer-learning
recipe (``optax.multi_transform`` with ``set_to_zero``) taken one step further: the frozen
leaves are not even carried through the update.

Schedule and defaults (paper)
-----------------------------
AdamW, peak learning rate ``5e-4``, ``3`` warm-up epochs (linear from ``lr / W`` to ``lr``
over the ``W`` warm-up steps), then cosine annealing to ``min_lr`` (0) at the end of
``80`` epochs; batch 16; 640x480 input; loss weights ``w_scale 1.0 (eta 0.2), w_edge 0.7
(sigma 1.0), w_norm 0.6, w_reg 0.5, BerHu alpha 0.9`` (:class:`DepthLossConfig`). The
schedule is evaluated per optimizer update (steps, not epochs).

**Weight decay**: the paper's table says ``0.001``, its text says ``0.01``. The default here
is **0.01**: the text states it as a deliberate choice ("to avoid overfitting, we assign a
weight decay of 0.01"), and it is also ``torch.optim.AdamW``'s default, i.e. what a PyTorch
script that does not set it gets. ``--weight_decay 0.001`` reproduces the table. The decay
is decoupled (``p -= lr * wd * p``, as PyTorch's AdamW) and applies to every trainable leaf
(one parameter group, as a PyTorch script that passes ``model.parameters()``).
ClearPose is fine-tuned for 40 epochs in the paper (``--epochs 40``).

Train state
-----------
A plain dict: ``{"step": int32 (batches consumed), "updates": int32 (optimizer updates
applied), "params": trainable tree, "opt_state": optax state, "rng": uint32 [2] PRNG key,
"nonfinite_skips": int32}``. The NaN/Inf guard: a step whose loss or gradient is not
finite leaves ``params``/``opt_state``/``updates`` unchanged, increments
``nonfinite_skips`` and is reported in the logs; ``step`` still advances (the batch is
consumed), so the data order is unaffected.

Data order and exact resume
---------------------------
Epoch ``e`` visits the training frames in ``np.random.default_rng([seed, e]).permutation``
order, in ``len(train) // batch_size`` full batches (the last partial batch is dropped so
that shapes are static). The position in the data is therefore a function of ``step``
alone; a checkpoint stores ``step``, ``updates``, the trainable params, the optimizer state
and the PRNG key (flip augmentation draws from ``fold_in(rng, step)``), so a resumed run
reproduces the uninterrupted run's losses exactly (bit for bit on CPU).

Checkpoints (Orbax ``CheckpointManager``) are written atomically (to a temporary directory
renamed on completion), the last ``keep_last`` are kept, and restoring walks the steps from
the newest down and takes the first that restores completely, so a save killed midway
leaves the previous checkpoint usable.

Data parallelism
----------------
One ``jax.sharding.Mesh`` over all devices (of all hosts when ``--distributed`` calls
``jax.distributed.initialize``) with a single ``"data"`` axis: batches are
``NamedSharding(mesh, P("data"))`` (each host loads only its slice of the global batch and
assembles the global array with ``jax.make_array_from_process_local_data``), params and
optimizer state are replicated (``P()``). The losses are batch-level means, so a run on N
devices computes the same global-batch gradient as a run on one (up to float summation
order).

Outputs in ``out_dir``: ``config.json``, ``metrics.jsonl`` (train and eval rows),
``train_log.csv``, ``eval_log.csv``, ``checkpoints/<step>/``, ``loss_curve.png``,
``scaler.npz`` + ``scaler.json`` (the trained leaves, flat ``.npz`` + JSON sidecar) and
``summary.json``.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import csv
import dataclasses
import json
import math
import os
import queue
import re
import sys
import threading
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Iterator, Mapping, Sequence

import numpy as np

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from singref6d_jax.losses import DepthLossConfig, total_depth_loss

__all__ = [
    "TrainConfig", "config_to_dict", "config_from_dict", "parse_args", "default_trainable",
    "partition_params", "merge_params", "make_lr_schedule", "make_optimizer",
    "depth_loss_fn", "flip_batch", "ModelSpec", "build_model", "tiny_model",
    "singref_model", "Trainer",
    "make_trainer", "make_mesh", "build_datasets", "batch_order", "load_batch",
    "Prefetcher", "Checkpointer", "MetricsLogger", "evaluate", "RunResult", "run", "main",
]

BATCH_KEYS = ("rgb", "depth", "valid", "obj_mask", "K")
_AUGMENT_STREAM = 0x61756721  # fold_in tag of the augmentation PRNG stream ("aug!")


# =============================================================================== config
@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Every setting of a fine-tuning run (defaults: the paper's, see the module docstring).

    Data:
      dataset: ``"synthetic"``, ``"bop"`` (e.g. Toyota-Light), ``"real275"`` (NOCS) or
        ``"clearpose"``. data_root: dataset directory (not used by ``"synthetic"``).
      bop_split: BOP split directory (``"test"``); nocs_split: ``"real_test"``/``"real_train"``.
      clearpose_step: keep every n-th ClearPose frame (paper: 100); clearpose_depth:
        ``"true"`` (completed GT depth) or ``"raw"``.
      train_fraction, split_seed: scene-level split (paper: 80 % of the scenes, fixed seed).
      height, width: network input size in pixels (paper: 480 x 640); frames of another
        size are resized on the host (RGB bilinear/area, depth and masks nearest, K scaled).
      d_min, d_max: ground-truth depth clamp range in metres (paper: 0.3, 8.0).
      flip: random horizontal flip augmentation (K's principal point mirrored).
      synthetic_scenes, synthetic_frames, synthetic_hole_fraction: synthetic dataset size
        and the fraction of depth pixels dropped.
      num_workers: host threads decoding frames; prefetch: batches queued ahead.
    Model:
      model: ``"singref"`` (DAv2 + token scalers) or ``"tiny"`` (a two-conv stand-in with
        the same ``{"depth", "scaler"}`` layout, for pipeline checks without weights).
      encoder: ``"vits"``, ``"vitb"`` or ``"vitl"``. weights: DAv2 weights -- a converted
        ``.npz``, an official file, a registry name (``dav2-metric-hypersim-vits``) or
        ``hf://...`` (:func:`singref6d_jax.weights.resolve_weights`); ``""`` = random init from ``seed`` (benchmarks,
        tests). max_depth: the metric head's depth scale (paper: 19.0). input_size: the
        network's shorter side after DAv2's preprocessing (518: 640x480 -> 686x518).
    Optimisation:
      epochs (80), batch_size (16, global over all devices), lr (5e-4), warmup_epochs (3),
      min_lr (0), weight_decay (0.01; the paper's table says 0.001, see the module
      docstring), b1, b2, eps (AdamW), grad_clip_norm (0 = off; else global-norm clip).
    Loss (``DepthLossConfig``): w_ssi, w_reg, reg_scales, berhu_alpha, w_scale, eta,
      w_edge, sigma, w_norm, lam.
    Runtime:
      seed: parameter init (random weights), data order and augmentation.
      out_dir: run directory. resume: continue from the newest complete checkpoint there.
      ckpt_every: checkpoint every n steps (0 = at every epoch end). keep_last: checkpoints
      kept. async_checkpoint: write checkpoints in the background.
      eval_every: evaluate every n epochs (0 = only at the end); eval_at_start: also
      evaluate the initial model (the frozen baseline); eval_max_frames: cap on evaluated
      frames (0 = all). log_every: steps per train log row. max_steps: stop after
      this many steps (0 = the full schedule; the schedule is unchanged). progress: tqdm bar.
      num_devices: devices in the data mesh (0 = all). distributed, coordinator_address,
      num_processes, process_id: ``jax.distributed.initialize`` (empty/0/-1 = auto-detect).
      compile_cache: directory of JAX's persistent compilation cache (``""`` = off); a
      process-wide JAX setting, applied by :func:`run` (use one directory per process).
    """

    # data
    dataset: str = "synthetic"
    data_root: str = ""
    bop_split: str = "test"
    nocs_split: str = "real_test"
    clearpose_step: int = 100
    clearpose_depth: str = "true"
    train_fraction: float = 0.8
    split_seed: int = 0
    height: int = 480
    width: int = 640
    d_min: float = 0.3
    d_max: float = 8.0
    flip: bool = False
    synthetic_scenes: int = 10
    synthetic_frames: int = 8
    synthetic_hole_fraction: float = 0.02
    num_workers: int = 4
    prefetch: int = 2
    # model
    model: str = "singref"
    encoder: str = "vits"
    weights: str = ""
    max_depth: float = 19.0
    input_size: int = 518
    # optimisation
    epochs: int = 80
    batch_size: int = 16
    lr: float = 5e-4
    warmup_epochs: float = 3.0
    min_lr: float = 0.0
    weight_decay: float = 0.01
    b1: float = 0.9
    b2: float = 0.999
    eps: float = 1e-8
    grad_clip_norm: float = 0.0
    # loss
    w_ssi: float = 1.0
    w_reg: float = 0.5
    reg_scales: int = 4
    berhu_alpha: float = 0.9
    w_scale: float = 1.0
    eta: float = 0.2
    w_edge: float = 0.7
    sigma: float = 1.0
    w_norm: float = 0.6
    lam: float = 1.0
    # runtime
    seed: int = 0
    out_dir: str = "outputs/train"
    resume: bool = True
    ckpt_every: int = 0
    keep_last: int = 3
    async_checkpoint: bool = False
    eval_every: int = 1
    eval_at_start: bool = False
    eval_max_frames: int = 0
    log_every: int = 10
    max_steps: int = 0
    progress: bool = True
    num_devices: int = 0
    distributed: bool = False
    coordinator_address: str = ""
    num_processes: int = 0
    process_id: int = -1
    compile_cache: str = ""

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            want = {"str": str, "int": int, "float": (int, float), "bool": bool}[f.type]
            if not isinstance(v, want) or (f.type != "bool" and isinstance(v, bool)):
                raise ValueError(f"{f.name}: got {v!r} ({type(v).__name__}), expected {f.type}")
            if f.type == "float" and not math.isfinite(v):
                raise ValueError(f"{f.name}: got {v!r}, expected a finite number")
        choices = {"dataset": ("synthetic", "bop", "real275", "clearpose"),
                   "model": ("singref", "tiny"), "encoder": ("vits", "vitb", "vitl"),
                   "clearpose_depth": ("true", "raw")}
        for name, ok in choices.items():
            if getattr(self, name) not in ok:
                raise ValueError(f"{name}: got {getattr(self, name)!r}, expected one of {ok}")
        positive = ("height", "width", "epochs", "batch_size", "clearpose_step",
                    "synthetic_scenes", "synthetic_frames", "keep_last", "log_every",
                    "reg_scales", "prefetch", "num_workers", "input_size")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{name}: got {getattr(self, name)!r}, expected >= 1")
        nonneg = ("warmup_epochs", "min_lr", "weight_decay", "grad_clip_norm", "ckpt_every",
                  "eval_every", "eval_max_frames", "max_steps", "num_devices",
                  "num_processes", "w_ssi", "w_reg", "berhu_alpha", "w_scale", "eta",
                  "w_edge", "sigma", "w_norm", "lam", "seed", "split_seed",
                  "synthetic_hole_fraction")
        for name in nonneg:
            if getattr(self, name) < 0:
                raise ValueError(f"{name}: got {getattr(self, name)!r}, expected >= 0")
        if not self.lr > 0:
            raise ValueError(f"lr: got {self.lr!r}, expected > 0")
        if self.min_lr > self.lr:
            raise ValueError(f"min_lr: got {self.min_lr!r}, expected <= lr = {self.lr!r}")
        if self.warmup_epochs > self.epochs:
            raise ValueError(f"warmup_epochs: got {self.warmup_epochs!r}, expected <= "
                             f"epochs = {self.epochs}")
        if not 0 < self.train_fraction <= 1:
            raise ValueError(f"train_fraction: got {self.train_fraction!r}, expected in (0, 1]")
        if not 0 < self.d_min < self.d_max:
            raise ValueError(f"d_min/d_max: got {self.d_min!r}, {self.d_max!r}, expected "
                             "0 < d_min < d_max (metres)")
        if not 0 <= self.b1 < 1 or not 0 <= self.b2 < 1 or not self.eps > 0:
            raise ValueError(f"b1/b2/eps: got {self.b1!r}, {self.b2!r}, {self.eps!r}, "
                             "expected 0 <= b1, b2 < 1 and eps > 0")
        if not self.synthetic_hole_fraction < 1:
            raise ValueError(f"synthetic_hole_fraction: got {self.synthetic_hole_fraction!r},"
                             " expected in [0, 1)")
        if not self.max_depth > 0:
            raise ValueError(f"max_depth: got {self.max_depth!r}, expected > 0 metres")

    def loss_config(self) -> DepthLossConfig:
        """The :class:`DepthLossConfig` of this run."""
        return DepthLossConfig(w_ssi=float(self.w_ssi), w_reg=float(self.w_reg),
                               reg_scales=self.reg_scales,
                               berhu_alpha=float(self.berhu_alpha),
                               w_scale=float(self.w_scale), eta=float(self.eta),
                               w_edge=float(self.w_edge), sigma=float(self.sigma),
                               w_norm=float(self.w_norm), lam=float(self.lam))


def config_to_dict(cfg: TrainConfig) -> dict:
    """JSON-able dict of every field."""
    return dataclasses.asdict(cfg)


def config_from_dict(d: Mapping[str, Any], base: TrainConfig | None = None) -> TrainConfig:
    """``TrainConfig`` from a dict (e.g. a saved ``config.json``); unknown keys raise
    ``ValueError`` naming them. Fields not in ``d`` keep ``base``'s values (defaults)."""
    names = {f.name: f for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise ValueError(f"config: got unknown keys {unknown}, expected TrainConfig fields")
    vals = {}
    for k, v in d.items():
        if names[k].type == "float" and isinstance(v, int) and not isinstance(v, bool):
            v = float(v)
        vals[k] = v
    return dataclasses.replace(base or TrainConfig(), **vals)


def _arg_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="scripts/train.py",
        description="Fine-tune SingRef6D's token scalers (frozen Depth-Anything-V2). Every "
                    "TrainConfig field is a flag (--name or --name-with-dashes); "
                    "--config loads a saved config.json first, flags override it.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--config", default=None, help="JSON config to start from (e.g. a run's "
                   "config.json)")
    defaults = TrainConfig()
    for f in dataclasses.fields(TrainConfig):
        flags = [f"--{f.name}"] + ([f"--{f.name.replace('_', '-')}"] if "_" in f.name else [])
        d = getattr(defaults, f.name)
        if f.type == "bool":
            p.add_argument(*flags, dest=f.name, action=argparse.BooleanOptionalAction,
                           default=argparse.SUPPRESS, help=f"(default {d})")
        else:
            typ = {"str": str, "int": int, "float": float}[f.type]
            p.add_argument(*flags, dest=f.name, type=typ, default=argparse.SUPPRESS,
                           metavar=f.type.upper(), help=f"(default {d!r})")
    return p


def parse_args(argv: Sequence[str] | None = None) -> TrainConfig:
    """``TrainConfig`` from command-line flags (``--lr 1e-3 --no-flip``; ``--config FILE``
    first, then the flags given)."""
    ns = vars(_arg_parser().parse_args(argv))
    path = ns.pop("config", None)
    base = TrainConfig()
    if path is not None:
        if not os.path.exists(path):
            raise FileNotFoundError(f"--config: missing file {path}")
        with open(path) as fh:
            base = config_from_dict(json.load(fh))
    return config_from_dict(ns, base)


# ======================================================================= param partition
def default_trainable(path: str) -> bool:
    """Trainable iff the ``"/"``-joined parameter path starts with ``"scaler/"``."""
    return path == "scaler" or path.startswith("scaler/")


def _as_filter(trainable_filter) -> Callable[[str], bool]:
    if trainable_filter is None:
        return default_trainable
    if isinstance(trainable_filter, str):
        rx = re.compile(trainable_filter)
        return lambda path: rx.search(path) is not None
    if not callable(trainable_filter):
        raise ValueError(f"trainable_filter: got {type(trainable_filter).__name__}, expected "
                         "None, a regex string or a callable(path) -> bool")
    return trainable_filter


def partition_params(params: Mapping, trainable_filter=None) -> tuple[dict, dict]:
    """Split a nested-dict tree into ``(trainable, frozen)`` nested dicts (same nesting,
    disjoint leaves, empty branches dropped) by ``trainable_filter`` on ``"a/b/c"`` paths.

    Raises ``ValueError`` if ``params`` is not a nested dict or nothing is trainable.
    """
    if not isinstance(params, Mapping):
        raise ValueError(f"params: got {type(params).__name__}, expected a nested dict")
    filt = _as_filter(trainable_filter)

    def split(node, prefix):
        tr, fr = {}, {}
        for k, v in node.items():
            path = f"{prefix}/{k}" if prefix else str(k)
            if isinstance(v, Mapping):
                a, b = split(v, path)
                if a:
                    tr[k] = a
                if b:
                    fr[k] = b
            elif filt(path):
                tr[k] = v
            else:
                fr[k] = v
        return tr, fr

    tr, fr = split(params, "")
    if not jax.tree_util.tree_leaves(tr):
        raise ValueError("trainable_filter: selected no parameter leaf; top-level keys are "
                         f"{sorted(params)} (the default trains the 'scaler' subtree)")
    return tr, fr


def merge_params(a: Mapping, b: Mapping) -> dict:
    """Deep union of two nested dicts with disjoint leaves (inverse of
    :func:`partition_params`); a leaf present in both raises ``ValueError``."""
    out = dict(a)
    for k, v in b.items():
        if k in out:
            if isinstance(out[k], Mapping) and isinstance(v, Mapping):
                out[k] = merge_params(out[k], v)
            else:
                raise ValueError(f"merge_params: key {k!r} is a leaf in both trees")
        else:
            out[k] = v
    return out


# =================================================================== optimizer, schedule
def make_lr_schedule(cfg: TrainConfig, steps_per_epoch: int) -> Callable:
    """Learning rate of the ``count``-th optimizer update (``count`` from 0).

    With ``W = round(warmup_epochs * steps_per_epoch)`` warm-up updates and
    ``T = epochs * steps_per_epoch`` in total, ``s = count + 1``:
    ``lr * s / W`` for ``s <= W``; then
    ``min_lr + (lr - min_lr) * (1 + cos(pi * (s - W) / (T - W))) / 2`` (``min_lr`` at
    ``s >= T``).
    """
    if steps_per_epoch < 1:
        raise ValueError(f"steps_per_epoch: got {steps_per_epoch!r}, expected >= 1")
    total = cfg.epochs * steps_per_epoch
    warm = int(round(cfg.warmup_epochs * steps_per_epoch))
    lr, lo = float(cfg.lr), float(cfg.min_lr)

    def schedule(count):
        s = jnp.asarray(count, jnp.float32) + 1.0
        warm_lr = lr * s / max(warm, 1)
        prog = jnp.clip((s - warm) / max(total - warm, 1), 0.0, 1.0)
        cos_lr = lo + 0.5 * (lr - lo) * (1.0 + jnp.cos(jnp.pi * prog))
        return jnp.where(s <= warm, warm_lr, cos_lr)

    return schedule


def make_optimizer(cfg: TrainConfig, steps_per_epoch: int
                   ) -> tuple[optax.GradientTransformation, Callable]:
    """``(optax transformation, lr schedule)``: optional global-norm clipping, then AdamW
    with decoupled weight decay ``cfg.weight_decay`` on every (trainable) leaf."""
    sched = make_lr_schedule(cfg, steps_per_epoch)
    tx = optax.adamw(sched, b1=cfg.b1, b2=cfg.b2, eps=cfg.eps,
                     weight_decay=float(cfg.weight_decay))
    if cfg.grad_clip_norm > 0:
        tx = optax.chain(optax.clip_by_global_norm(float(cfg.grad_clip_norm)), tx)
    return tx, sched


# ================================================================================ losses
def depth_loss_fn(loss_cfg: DepthLossConfig = DepthLossConfig()) -> Callable:
    """``loss_fn(pred, batch) -> (total, parts)``: the paper's ``L_depth``
    (:func:`singref6d_jax.losses.total_depth_loss`) of ``pred`` ``[B, H, W]`` metres against
    ``batch["depth"]`` over ``batch["valid"]`` (global terms) and ``valid & obj_mask``
    (local terms), with ``batch["rgb"]`` for ``L_edge`` and ``batch["K"]`` for ``L_norm``."""
    if not isinstance(loss_cfg, DepthLossConfig):
        raise ValueError(f"loss_cfg: got {type(loss_cfg).__name__}, expected DepthLossConfig")

    def loss_fn(pred, batch):
        return total_depth_loss(pred, batch["depth"], batch["valid"], batch["obj_mask"],
                                batch["rgb"], batch["K"], loss_cfg)

    return loss_fn


def flip_batch(batch: Mapping[str, jax.Array], flip: jax.Array) -> dict:
    """Mirror the images of ``batch`` left-right where ``flip`` (bool ``[B]``) is set.

    ``rgb``/``depth``/``valid``/``obj_mask`` (``[B, H, W, ...]``) are reversed along ``W``;
    ``K``'s principal point becomes ``cx' = W - 1 - cx`` (pixel centres at integers) and its
    skew changes sign, so back-projecting a flipped pixel with the flipped K gives the
    mirrored (x -> -x) camera-frame point. Other keys pass through."""
    out = dict(batch)
    W = batch["rgb"].shape[2]
    for k in ("rgb", "depth", "valid", "obj_mask"):
        x = batch[k]
        f = flip.reshape((-1,) + (1,) * (x.ndim - 1))
        out[k] = jnp.where(f, x[:, :, ::-1], x)
    K = batch["K"]
    cx = jnp.where(flip, (W - 1) - K[:, 0, 2], K[:, 0, 2])
    skew = jnp.where(flip, -K[:, 0, 1], K[:, 0, 1])
    out["K"] = K.at[:, 0, 2].set(cx).at[:, 0, 1].set(skew)
    return out


# ================================================================================= models
@dataclasses.dataclass(frozen=True, eq=False)
class ModelSpec:
    """A model for the trainer.

    Attributes:
      apply: ``apply(params, rgb uint8 [B, H, W, 3]) -> depth float32 [B, H, W]`` metres.
      params: full nested-dict parameter tree (``{"depth": ..., "scaler": ...}``).
      trainable: filter on ``"/"`` paths (callable or regex), ``None`` = the ``scaler``
        subtree. name: for logs. config: JSON-able model config for the exported sidecar.
    """
    apply: Callable
    params: Mapping
    trainable: Any = None
    name: str = "model"
    config: Mapping = dataclasses.field(default_factory=dict)


def tiny_model(key: jax.Array, *, features: int = 8) -> ModelSpec:
    """A two-convolution stand-in with SingRefDepth's ``{"depth", "scaler"}`` layout.

    ``depth`` (frozen): 3x3 conv (3 -> F) + ReLU, 3x3 conv (F -> F) + ReLU, 1x1 conv head,
    ``softplus + 0.3`` (metres). ``scaler`` (trainable): a zero-initialised residual 3x3 conv
    on the features and a dynamic scale ``s = Dense(mean_hw features)`` (kernel 0, bias 1),
    multiplying the depth, so the scaled model equals the frozen one at initialisation."""
    import flax.linen as nn

    class _Feat(nn.Module):
        @nn.compact
        def __call__(self, x):
            x = nn.relu(nn.Conv(features, (3, 3), name="conv1")(x))
            return nn.relu(nn.Conv(features, (3, 3), name="conv2")(x))

    class _Head(nn.Module):
        @nn.compact
        def __call__(self, f):
            return jax.nn.softplus(nn.Conv(1, (1, 1), name="out")(f)[..., 0]) + 0.3

    class _Scaler(nn.Module):
        @nn.compact
        def __call__(self, f):
            d = nn.Conv(features, (3, 3), kernel_init=nn.initializers.zeros, name="res")(f)
            s = nn.Dense(1, kernel_init=nn.initializers.zeros,
                         bias_init=nn.initializers.ones, name="dyn")(f.mean(axis=(1, 2)))
            return f + d, s[:, 0]

    feat, head, scal = _Feat(), _Head(), _Scaler()
    k1, k2, k3 = jax.random.split(key, 3)
    x0 = jnp.zeros((1, 14, 14, 3), jnp.float32)
    f0 = jnp.zeros((1, 14, 14, features), jnp.float32)
    params = {"depth": {"feat": feat.init(k1, x0)["params"],
                        "head": head.init(k2, f0)["params"]},
              "scaler": scal.init(k3, f0)["params"]}

    def apply(p, rgb):
        x = jnp.asarray(rgb, jnp.float32) / 255.0 - 0.5
        f = feat.apply({"params": p["depth"]["feat"]}, x)
        f, s = scal.apply({"params": p["scaler"]}, f)
        return head.apply({"params": p["depth"]["head"]}, f) * s[:, None, None]

    return ModelSpec(apply=apply, params=params, name="tiny",
                     config={"model": "tiny", "features": features})


def singref_model(mcfg, key: jax.Array, *, depth_params: Mapping | None = None,
                  input_size: int | None = None) -> ModelSpec:
    """:class:`ModelSpec` of SingRef6D's depth model
    (:mod:`singref6d_jax.models.singref_depth`).

    Args:
      mcfg: ``SingRefDepthConfig``. key: PRNG key for ``init`` (the scalers; and the DAv2
        weights when ``depth_params`` is None).
      depth_params: frozen DAv2 parameters of ``mcfg.depth`` (``None`` = random).
      input_size: the network's shorter side (default ``mcfg.depth.input_size``, 518).
    ``apply`` is ``predict_depth``: official DAv2 preprocessing of the uint8 RGB batch, the
    scaled model, align-corners bilinear back to the input ``H x W`` (metres).
    """
    from singref6d_jax.models import singref_depth as sd

    if not isinstance(mcfg, sd.SingRefDepthConfig):
        raise ValueError(f"mcfg: got {type(mcfg).__name__}, expected SingRefDepthConfig")
    params = sd.init(key, mcfg, depth_params=depth_params)
    size = int(mcfg.depth.input_size if input_size is None else input_size)

    def apply(p, rgb):
        return sd.predict_depth(p, mcfg, rgb, input_size=size)

    return ModelSpec(apply=apply, params=params, name=f"singref-{mcfg.depth.encoder}",
                     config={"model": "singref", "depth": mcfg.depth.to_dict(),
                             "scaler": dataclasses.asdict(mcfg.scaler),
                             "use_token_scaler": mcfg.use_token_scaler,
                             "use_dynamic_scale": mcfg.use_dynamic_scale,
                             "input_size": size})


def _singref_model(cfg: TrainConfig, key: jax.Array) -> ModelSpec:
    """SingRefDepth for ``cfg``: the metric DAv2 head with ``max_depth = cfg.max_depth``
    (paper: 19.0), the architecture of ``cfg.weights`` (converted with
    ``scripts/convert_weights.py``) or of ``cfg.encoder`` with random weights."""
    from singref6d_jax.models import depth_anything as dav2
    from singref6d_jax.models import singref_depth as sd

    depth_params = None
    if cfg.weights:
        from singref6d_jax.weights import resolve_weights

        # a converted .npz, an official file, a registry name or hf://...
        path = resolve_weights(cfg.weights, "depth", what="weights")
        depth_params, dcfg = dav2.load_pretrained(path)
        if not dcfg.metric:
            warnings.warn(f"weights {path}: a relative (disparity) DAv2 checkpoint; training "
                          "it with the metric head (sigmoid x max_depth)", RuntimeWarning)
        dcfg = dcfg.replace(metric=True, max_depth=float(cfg.max_depth))
    else:
        dcfg = dav2.get_config(cfg.encoder, metric=True, max_depth=float(cfg.max_depth))
    return singref_model(sd.SingRefDepthConfig(depth=dcfg), key, depth_params=depth_params,
                         input_size=cfg.input_size)


def build_model(cfg: TrainConfig, key: jax.Array | None = None) -> ModelSpec:
    """The :class:`ModelSpec` named by ``cfg.model`` (params from ``key`` or ``cfg.seed``)."""
    key = jax.random.PRNGKey(cfg.seed) if key is None else key
    if cfg.model == "tiny":
        return tiny_model(key)
    return _singref_model(cfg, key)


# ================================================================================ trainer
def make_mesh(num_devices: int = 0, devices: Sequence | None = None) -> Mesh:
    """1-D ``Mesh`` with axis ``"data"`` over ``devices`` (default: all global devices, or
    the first ``num_devices`` of them)."""
    devs = list(jax.devices() if devices is None else devices)
    if num_devices:
        if num_devices > len(devs):
            raise ValueError(f"num_devices: got {num_devices}, expected <= {len(devs)} "
                             "available devices")
        if jax.process_count() > 1 and num_devices != len(devs):
            raise ValueError(f"num_devices: got {num_devices}, expected 0 (all) in a "
                             f"multi-process run ({jax.process_count()} processes)")
        devs = devs[:num_devices]
    return Mesh(np.array(devs), ("data",))


class Trainer:
    """Jitted train / eval steps over a data-parallel mesh. Build with :func:`make_trainer`.

    Attributes:
      mesh, optimizer, schedule, trace_counts (``{"train_step": n, "eval_step": n}``,
      incremented once per trace).
    """

    def __init__(self, model_apply: Callable, loss_fn: Callable, trainable_filter,
                 optimizer: optax.GradientTransformation, schedule: Callable, *, mesh: Mesh,
                 flip: bool = False, d_min: float = 0.3, d_max: float = 8.0):
        self.model_apply = model_apply
        self.loss_fn = loss_fn
        self.trainable_filter = _as_filter(trainable_filter)
        self.optimizer = optimizer
        self.schedule = schedule
        self.mesh = mesh
        self.flip = bool(flip)
        self.d_min, self.d_max = float(d_min), float(d_max)
        self.replicated = NamedSharding(mesh, P())
        self.data_sharding = NamedSharding(mesh, P("data"))
        self.trace_counts = {"train_step": 0, "eval_step": 0}
        donate = (0,) if jax.default_backend() != "cpu" else ()
        self.train_step = jax.jit(
            self._train_step, donate_argnums=donate,
            in_shardings=(self.replicated, self.replicated, self.data_sharding),
            out_shardings=(self.replicated, self.replicated))
        self.eval_step = jax.jit(
            self._eval_step,
            in_shardings=(self.replicated, self.replicated, self.data_sharding),
            out_shardings=self.data_sharding)

    @property
    def num_devices(self) -> int:
        return self.mesh.devices.size

    def partition(self, params: Mapping) -> tuple[dict, dict]:
        """``(trainable, frozen)`` by this trainer's filter."""
        return partition_params(params, self.trainable_filter)

    def init_state(self, trainable: Mapping, seed: int = 0) -> dict:
        """Fresh train state (replicated on the mesh) for the trainable leaves."""
        # a copy: the state is donated to the step on accelerators
        params = jax.tree.map(lambda x: jnp.array(x, copy=True), dict(trainable))
        state = {"step": jnp.int32(0), "updates": jnp.int32(0), "params": params,
                 "opt_state": self.optimizer.init(params),
                 "rng": jax.random.fold_in(jax.random.PRNGKey(int(seed)), _AUGMENT_STREAM),
                 "nonfinite_skips": jnp.int32(0)}
        return jax.device_put(state, self.replicated)

    def place_frozen(self, frozen: Mapping) -> dict:
        """Frozen params replicated on the mesh (never modified afterwards)."""
        return jax.device_put(jax.tree.map(jnp.asarray, dict(frozen)), self.replicated)

    def abstract_state(self, state: Mapping) -> dict:
        """``ShapeDtypeStruct`` tree (with replicated shardings) of ``state``, for restore."""
        return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype,
                                                           sharding=self.replicated), state)

    def shard_batch(self, local: Mapping[str, np.ndarray], global_batch: int) -> dict:
        """Global ``P("data")``-sharded arrays from this process's slice of a batch."""
        out = {}
        for k, v in local.items():
            gshape = (global_batch,) + tuple(v.shape[1:])
            out[k] = jax.make_array_from_process_local_data(self.data_sharding, v, gshape)
        return out

    # ------------------------------------------------------------------ traced functions
    def _predict(self, trainable, frozen, rgb):
        return self.model_apply(merge_params(trainable, frozen), rgb)

    def _train_step(self, state, frozen, batch):
        self.trace_counts["train_step"] += 1
        step = state["step"]
        if self.flip:
            key = jax.random.fold_in(state["rng"], step)
            batch = flip_batch(batch, jax.random.bernoulli(key, 0.5, (batch["rgb"].shape[0],)))

        def loss_of(tp):
            pred = self._predict(tp, frozen, batch["rgb"])
            loss, parts = self.loss_fn(pred, batch)
            return loss, parts

        (loss, parts), grads = jax.value_and_grad(loss_of, has_aux=True)(state["params"])
        gnorm = optax.tree.norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(gnorm)
        updates, new_opt = self.optimizer.update(grads, state["opt_state"], state["params"])
        new_params = optax.apply_updates(state["params"], updates)

        def keep(new, old):
            return jnp.where(finite, new, old)

        new_state = {
            "step": step + 1,
            "updates": state["updates"] + finite.astype(jnp.int32),
            "params": jax.tree.map(keep, new_params, state["params"]),
            "opt_state": jax.tree.map(keep, new_opt, state["opt_state"]),
            "rng": state["rng"],
            "nonfinite_skips": state["nonfinite_skips"] + (~finite).astype(jnp.int32),
        }
        metrics = {"loss": loss, "grad_norm": gnorm, "finite": finite,
                   "lr": self.schedule(state["updates"]),
                   **{k: v for k, v in parts.items()}}
        return new_state, metrics

    def _eval_step(self, trainable, frozen, batch):
        from singref6d_jax.metrics.depth import depth_metrics

        self.trace_counts["eval_step"] += 1
        pred = self._predict(trainable, frozen, batch["rgb"])
        full = depth_metrics(pred, batch["depth"], batch["valid"], d_min=self.d_min,
                             d_max=self.d_max)
        obj = depth_metrics(pred, batch["depth"], batch["valid"] & batch["obj_mask"],
                            d_min=self.d_min, d_max=self.d_max)
        return {"all": full, "obj": obj}


def make_trainer(model_apply: Callable, loss_fn: Callable | None = None,
                 trainable_filter=None, *, cfg: TrainConfig, steps_per_epoch: int,
                 mesh: Mesh | None = None) -> Trainer:
    """A :class:`Trainer` for ``model_apply`` with ``cfg``'s optimizer and schedule.

    Args:
      model_apply: ``(params, rgb uint8 [B, H, W, 3]) -> depth [B, H, W]`` metres.
      loss_fn: ``(pred, batch) -> (scalar, parts)``; default
        ``depth_loss_fn(cfg.loss_config())``.
      trainable_filter: callable on ``"/"`` paths or regex; default ``scaler`` subtree.
      cfg: :class:`TrainConfig`. steps_per_epoch: batches per epoch (for the schedule).
      mesh: data mesh (default :func:`make_mesh` ``(cfg.num_devices)``).
    """
    if not isinstance(cfg, TrainConfig):
        raise ValueError(f"cfg: got {type(cfg).__name__}, expected TrainConfig")
    if not callable(model_apply):
        raise ValueError(f"model_apply: got {type(model_apply).__name__}, expected a callable")
    mesh = make_mesh(cfg.num_devices) if mesh is None else mesh
    n = mesh.devices.size
    if cfg.batch_size % n:
        raise ValueError(f"batch_size: got {cfg.batch_size}, expected a multiple of the "
                         f"{n} devices of the data mesh")
    tx, sched = make_optimizer(cfg, steps_per_epoch)
    loss_fn = depth_loss_fn(cfg.loss_config()) if loss_fn is None else loss_fn
    return Trainer(model_apply, loss_fn, trainable_filter, tx, sched, mesh=mesh,
                   flip=cfg.flip, d_min=cfg.d_min, d_max=cfg.d_max)


# =================================================================================== data
def build_datasets(cfg: TrainConfig):
    """``(train, test)`` :class:`~singref6d_jax.data.base.DepthDataset` for ``cfg.dataset``
    with the scene-level split. A missing dataset path or file raises
    ``FileNotFoundError`` (``MissingFileError``) naming it."""
    from singref6d_jax.data.base import DepthDataset

    if cfg.dataset == "synthetic":
        from singref6d_jax.data.synthetic_dataset import SyntheticSource

        src = SyntheticSource(cfg.synthetic_scenes, cfg.synthetic_frames,
                              hw=(cfg.height, cfg.width), seed=cfg.seed,
                              hole_fraction=cfg.synthetic_hole_fraction)
    else:
        if not cfg.data_root:
            raise ValueError(f"data_root: got '', expected the {cfg.dataset} dataset "
                             "directory")
        if not os.path.exists(cfg.data_root):
            from singref6d_jax.data.base import MissingFileError

            raise MissingFileError(f"data_root: missing file or directory {cfg.data_root} "
                                   f"(dataset {cfg.dataset!r})")
        if cfg.dataset == "bop":
            from singref6d_jax.data.bop import BOPDataset

            src = BOPDataset(cfg.data_root, split=cfg.bop_split)
        elif cfg.dataset == "real275":
            from singref6d_jax.data.nocs import NOCSDataset

            src = NOCSDataset(cfg.data_root, split=cfg.nocs_split)
        else:
            from singref6d_jax.data.clearpose import ClearPoseDataset

            src = ClearPoseDataset(cfg.data_root, depth=cfg.clearpose_depth,
                                   step=cfg.clearpose_step)
    kw = dict(train_fraction=cfg.train_fraction, seed=cfg.split_seed, d_min=cfg.d_min,
              d_max=cfg.d_max)
    return DepthDataset(src, "train", **kw), DepthDataset(src, "test", **kw)


def batch_order(n: int, batch_size: int, seed: int, epoch: int) -> np.ndarray:
    """int64 ``[n // batch_size, batch_size]`` frame indices of epoch ``epoch``: the seeded
    permutation ``default_rng([seed, epoch]).permutation(n)``, last partial batch dropped."""
    steps = n // batch_size
    perm = np.random.default_rng([int(seed), int(epoch)]).permutation(n)
    return perm[: steps * batch_size].reshape(steps, batch_size)


def _resize_nearest(x: np.ndarray, H: int, W: int) -> np.ndarray:
    h, w = x.shape[:2]
    rows = np.minimum(((np.arange(H) + 0.5) * h / H).astype(np.int64), h - 1)
    cols = np.minimum(((np.arange(W) + 0.5) * w / W).astype(np.int64), w - 1)
    return x[rows][:, cols]


def _prepare_sample(s: Mapping, H: int, W: int, where: str) -> dict:
    for k in BATCH_KEYS:
        if k not in s:
            raise ValueError(f"{where}: missing key {k!r}, expected a dict with {BATCH_KEYS}")
    rgb = np.asarray(s["rgb"])
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"{where}: rgb has shape {rgb.shape} dtype {rgb.dtype}, expected "
                         "uint8 [H, W, 3]")
    h, w = rgb.shape[:2]
    depth = np.asarray(s["depth"], np.float32)
    valid = np.asarray(s["valid"], bool)
    obj = np.asarray(s["obj_mask"], bool)
    K = np.array(s["K"], np.float32)
    for k, v in (("depth", depth), ("valid", valid), ("obj_mask", obj)):
        if v.shape != (h, w):
            raise ValueError(f"{where}: {k} has shape {v.shape}, expected {(h, w)} like rgb")
    if K.shape != (3, 3):
        raise ValueError(f"{where}: K has shape {K.shape}, expected [3, 3]")
    if (h, w) != (H, W):
        import cv2

        sx, sy = W / w, H / h
        interp = cv2.INTER_AREA if (sx < 1 and sy < 1) else cv2.INTER_LINEAR
        rgb = cv2.resize(rgb, (W, H), interpolation=interp)
        depth, valid, obj = (_resize_nearest(a, H, W) for a in (depth, valid, obj))
        K[0, 0] *= sx
        K[0, 1] *= sx
        K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
        K[1, 1] *= sy
        K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return {"rgb": np.ascontiguousarray(rgb), "depth": depth, "valid": valid,
            "obj_mask": obj, "K": K}


def _blank_sample(H: int, W: int) -> dict:
    K = np.array([[W, 0, (W - 1) / 2], [0, W, (H - 1) / 2], [0, 0, 1]], np.float32)
    return {"rgb": np.zeros((H, W, 3), np.uint8), "depth": np.zeros((H, W), np.float32),
            "valid": np.zeros((H, W), bool), "obj_mask": np.zeros((H, W), bool), "K": K}


def load_batch(ds, indices: Sequence[int], hw: tuple[int, int],
               pool: concurrent.futures.Executor | None = None) -> dict[str, np.ndarray]:
    """Stack ``ds[i]`` for ``i`` in ``indices`` (``-1`` = an empty padding frame with no
    valid pixel) into ``{key: [len(indices), ...]}`` NumPy arrays of size ``hw``."""
    H, W = hw

    def one(i):
        i = int(i)
        if i < 0:
            return _blank_sample(H, W)
        return _prepare_sample(ds[i], H, W, f"dataset item {i}")

    items = list(pool.map(one, indices)) if pool is not None else [one(i) for i in indices]
    return {k: np.stack([it[k] for it in items]) for k in BATCH_KEYS}


class Prefetcher:
    """Runs ``produce()`` (an iterator factory) in a background thread, ``size`` items
    ahead; iterating yields its items in order and re-raises its exceptions."""

    _END = object()

    def __init__(self, produce: Callable[[], Iterator], size: int = 2):
        self._q: queue.Queue = queue.Queue(maxsize=max(1, int(size)))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._work, args=(produce,), daemon=True)
        self._thread.start()

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _work(self, produce):
        try:
            for item in produce():
                if not self._put(("item", item)):
                    return
            self._put(("end", None))
        except BaseException as e:  # noqa: BLE001 - forwarded to the consumer
            self._put(("error", e))

    def __iter__(self):
        while True:
            kind, item = self._q.get()
            if kind == "item":
                yield item
            elif kind == "end":
                return
            else:
                raise item

    def close(self):
        self._stop.set()
        self._thread.join(timeout=10)


# ============================================================================ checkpoints
class Checkpointer:
    """Orbax ``CheckpointManager`` over ``directory``: atomic saves, last ``keep_last``
    kept; :meth:`restore_latest` takes the newest step that restores completely."""

    def __init__(self, directory: str | os.PathLike, keep_last: int = 3,
                 async_save: bool = False):
        import orbax.checkpoint as ocp

        self._ocp = ocp
        self.directory = Path(directory).absolute()
        opts = ocp.CheckpointManagerOptions(max_to_keep=int(keep_last), create=True,
                                            enable_async_checkpointing=bool(async_save))
        self.manager = ocp.CheckpointManager(self.directory, options=opts)
        self.restore_errors: list[tuple[int, str]] = []

    def steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def save(self, step: int, state: Mapping, meta: Mapping) -> bool:
        """Write ``state`` (a pytree of arrays) and ``meta`` (JSON) as step ``step``;
        returns False if that step already exists."""
        ocp = self._ocp
        self.manager.reload()
        if int(step) in self.manager.all_steps():
            return False
        self.manager.save(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(dict(meta))),
            force=True)
        return True

    def restore(self, step: int, abstract_state: Mapping) -> tuple[dict, dict]:
        ocp = self._ocp
        r = self.manager.restore(int(step), args=ocp.args.Composite(
            state=ocp.args.StandardRestore(abstract_state), meta=ocp.args.JsonRestore()))
        return r["state"], dict(r["meta"])

    def restore_latest(self, abstract_state: Mapping) -> tuple[dict, dict, int] | None:
        """``(state, meta, step)`` of the newest restorable step, or ``None`` if there is
        none. Steps that fail to restore (e.g. a save killed midway) are skipped with a
        warning and listed in ``restore_errors``."""
        self.manager.reload()
        for step in sorted(self.manager.all_steps(), reverse=True):
            try:
                state, meta = self.restore(step, abstract_state)
            except Exception as e:  # noqa: BLE001 - incomplete/corrupt step: try older
                msg = f"{type(e).__name__}: {str(e)[:300]}"
                self.restore_errors.append((step, msg))
                warnings.warn(f"checkpoint step {step} in {self.directory} is incomplete or "
                              f"unreadable ({msg}); trying an older one", RuntimeWarning)
                continue
            return state, meta, step
        return None

    def wait(self):
        self.manager.wait_until_finished()

    def close(self):
        self.manager.wait_until_finished()
        self.manager.close()


# ================================================================================ logging
class MetricsLogger:
    """``metrics.jsonl`` (every row, with ``"kind"``), ``train_log.csv``, ``eval_log.csv``.

    ``resume_step``: keep only the rows with ``step <= resume_step`` of an earlier run (the
    rows a killed run wrote after its last checkpoint are dropped); ``None`` starts fresh.
    ``enabled=False`` (non-main processes) writes nothing.
    """

    def __init__(self, out_dir: str | os.PathLike, resume_step: int | None = None,
                 enabled: bool = True):
        self.dir = Path(out_dir)
        self.enabled = enabled
        self.jsonl = self.dir / "metrics.jsonl"
        self.rows: list[dict] = []
        if not enabled:
            return
        if resume_step is not None and self.jsonl.exists():
            with open(self.jsonl) as fh:
                for line in fh:
                    line = line.strip()
                    if line:
                        r = json.loads(line)
                        if r.get("step", 0) <= resume_step:
                            self.rows.append(r)
        with open(self.jsonl, "w") as fh:
            for r in self.rows:
                fh.write(json.dumps(r) + "\n")
        self._rewrite_csv("train")
        self._rewrite_csv("eval")

    def _csv_path(self, kind: str) -> Path:
        return self.dir / f"{kind}_log.csv"

    def _rewrite_csv(self, kind: str):
        rows = [r for r in self.rows if r.get("kind") == kind]
        path = self._csv_path(kind)
        if not rows:
            if path.exists():
                path.unlink()
            return
        cols = list(rows[0])
        with open(path, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)

    def log(self, kind: str, row: Mapping) -> dict:
        r = {"kind": kind, **row}
        self.rows.append(r)
        if not self.enabled:
            return r
        with open(self.jsonl, "a") as fh:
            fh.write(json.dumps(r) + "\n")
        path = self._csv_path(kind)
        new = not path.exists()
        if new:
            cols = list(r)
        else:
            with open(path, newline="") as fh:
                cols = next(csv.reader(fh))
        with open(path, "a", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerow(r)
        return r


def plot_loss_curve(rows: Sequence[Mapping], path: str | os.PathLike) -> Path:
    """PNG of the train loss per logged step and, if any, the eval AbsRel (Agg canvas)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    tr = [(r["step"], r["loss"]) for r in rows if r.get("kind") == "train"
          and r.get("loss") is not None]
    ev = [(r["step"], r["all/abs_rel"]) for r in rows if r.get("kind") == "eval"
          and "all/abs_rel" in r]
    fig = Figure(figsize=(7, 4), dpi=100)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    if tr:
        s, l = zip(*tr)
        ax.plot(s, l, lw=1.2, color="tab:blue", label="train loss")
    ax.set_xlabel("step")
    ax.set_ylabel("L_depth")
    ax.grid(alpha=0.3)
    handles = list(ax.get_lines())
    if ev:
        ax2 = ax.twinx()
        s, a = zip(*ev)
        handles += ax2.plot(s, a, "o-", color="tab:orange", label="eval AbsRel (all pixels)")
        ax2.set_ylabel("eval AbsRel")
    ax.set_title("token-scaler fine-tuning")
    if handles:
        ax.legend(handles=handles, loc="upper right")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    return path


# ============================================================================= evaluation
def _to_host(x) -> np.ndarray:
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        if x.sharding.is_fully_replicated:
            return np.asarray(x.addressable_data(0))
        from jax.experimental import multihost_utils

        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


def evaluate(trainer: Trainer, state: Mapping, frozen: Mapping, ds, *, batch_size: int,
             hw: tuple[int, int], max_frames: int = 0,
             pool: concurrent.futures.Executor | None = None) -> dict:
    """Depth metrics of the paper's appendix over ``ds`` (all valid pixels: ``all/*``;
    valid pixels on the objects: ``obj/*``), averaged over images with a valid pixel
    (:func:`singref6d_jax.metrics.depth.mean_depth_metrics`). The last batch is padded with
    empty frames (excluded by their zero pixel count)."""
    from singref6d_jax.metrics.depth import mean_depth_metrics

    n = len(ds) if not max_frames else min(len(ds), int(max_frames))
    if n == 0:
        return {}
    P_ = jax.process_count()
    pi = jax.process_index()
    lb = batch_size // P_
    per = {"all": [], "obj": []}
    for start in range(0, n, batch_size):
        idx = np.arange(start, start + batch_size)
        idx = np.where(idx < n, idx, -1)
        local = load_batch(ds, idx[pi * lb:(pi + 1) * lb], hw, pool)
        out = trainer.eval_step(state["params"], frozen, trainer.shard_batch(local,
                                                                             batch_size))
        out = jax.tree.map(_to_host, out)
        for k in per:
            per[k].append({m: v[: max(0, min(batch_size, n - start))]
                           for m, v in out[k].items()})
    res = {}
    for k, parts in per.items():
        for m, v in mean_depth_metrics(parts).items():
            res[f"{k}/{m}"] = v
    return res


# ==================================================================================== run
@dataclasses.dataclass(eq=False)
class RunResult:
    """What :func:`run` returns.

    Attributes:
      state: final train state (device arrays). frozen: the frozen params used.
      losses: ``[(step, loss or None)]`` for every step run in this call (``step`` = the
        1-based index of the step, ``None`` for a skipped non-finite step).
      eval: the last evaluation's metrics. summary: JSON-able summary (``summary.json``).
      trainer: the :class:`Trainer`.
    """
    state: dict
    frozen: dict
    losses: list
    eval: dict
    summary: dict
    trainer: Trainer


_DISTRIBUTED_DONE = [False]


def _maybe_init_distributed(cfg: TrainConfig):
    if not cfg.distributed or _DISTRIBUTED_DONE[0]:
        return
    jax.distributed.initialize(
        coordinator_address=cfg.coordinator_address or None,
        num_processes=cfg.num_processes or None,
        process_id=cfg.process_id if cfg.process_id >= 0 else None)
    _DISTRIBUTED_DONE[0] = True


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True))
    tmp.replace(path)


_RESUME_KEYS = ("batch_size", "seed", "epochs", "steps_per_epoch", "train_frames")


def run(cfg: TrainConfig, *, model: ModelSpec | None = None, train_ds=None, eval_ds=None,
        loss_fn: Callable | None = None, mesh: Mesh | None = None) -> RunResult:
    """Fine-tune per ``cfg`` (see the module docstring for outputs and resume).

    Args:
      cfg: :class:`TrainConfig`.
      model: a :class:`ModelSpec` (default :func:`build_model` ``(cfg)``).
      train_ds, eval_ds: datasets (``len`` and ``ds[i] -> dict`` with ``rgb`` uint8
        ``[H, W, 3]``, ``depth`` float32 ``[H, W]`` m, ``valid``, ``obj_mask`` bool
        ``[H, W]``, ``K`` ``[3, 3]``); default :func:`build_datasets` ``(cfg)``.
        ``eval_ds=None`` with a given ``train_ds`` skips evaluation.
      loss_fn: default ``depth_loss_fn(cfg.loss_config())``. mesh: default all devices.
    """
    if not isinstance(cfg, TrainConfig):
        raise ValueError(f"cfg: got {type(cfg).__name__}, expected TrainConfig")
    _maybe_init_distributed(cfg)
    if cfg.compile_cache:
        jax.config.update("jax_compilation_cache_dir", os.fspath(cfg.compile_cache))
    main_proc = jax.process_index() == 0
    out = Path(cfg.out_dir)
    if main_proc:
        out.mkdir(parents=True, exist_ok=True)
    if train_ds is None:
        train_ds, eval_ds = build_datasets(cfg)
    n_train = len(train_ds)
    B = cfg.batch_size
    spe = n_train // B
    if spe < 1:
        raise ValueError(f"batch_size: got {B}, expected <= the {n_train} training frames "
                         "(one full batch per step)")
    if B % jax.process_count():
        raise ValueError(f"batch_size: got {B}, expected a multiple of the "
                         f"{jax.process_count()} processes")
    total = cfg.epochs * spe
    end = min(total, cfg.max_steps) if cfg.max_steps else total

    model = build_model(cfg) if model is None else model
    trainer = make_trainer(model.apply, loss_fn, model.trainable, cfg=cfg,
                           steps_per_epoch=spe, mesh=mesh)
    trainable, frozen = trainer.partition(model.params)
    frozen = trainer.place_frozen(frozen)
    state = trainer.init_state(trainable, cfg.seed)

    ckpt = Checkpointer(out / "checkpoints", cfg.keep_last, cfg.async_checkpoint)
    cfg_dict = config_to_dict(cfg)
    meta_base = {"batch_size": B, "seed": cfg.seed, "epochs": cfg.epochs,
                 "steps_per_epoch": spe, "train_frames": n_train, "model": model.name}
    start, resumed_from = 0, None
    if cfg.resume:
        got = ckpt.restore_latest(trainer.abstract_state(state))
        if got is not None:
            rstate, rmeta, rstep = got
            for k in _RESUME_KEYS:
                if rmeta.get(k) != meta_base[k]:
                    raise ValueError(
                        f"resume: checkpoint step {rstep} in {ckpt.directory} was written "
                        f"with {k}={rmeta.get(k)!r}, this run has {k}={meta_base[k]!r}; "
                        "use a fresh out_dir or --no-resume")
            state, start, resumed_from = rstate, int(rmeta["step"]), rstep
    elif ckpt.steps():
        raise ValueError(f"resume: got --no-resume but {ckpt.directory} already holds "
                         f"checkpoints {ckpt.steps()}; use a fresh out_dir or --resume")
    if main_proc:
        _write_json(out / "config.json", cfg_dict)
    logger = MetricsLogger(out, resume_step=start if resumed_from is not None else None,
                           enabled=main_proc)

    def save(step_now: int):
        meta = dict(meta_base, step=int(step_now), epoch=int(step_now // spe),
                    nonfinite_skips=int(_to_host(state["nonfinite_skips"])),
                    config=cfg_dict, time=time.time())
        ckpt.save(step_now, state, meta)

    pool = concurrent.futures.ThreadPoolExecutor(max(1, cfg.num_workers))
    P_, pi = jax.process_count(), jax.process_index()
    lb = B // P_

    def produce():
        orders = {}
        for s in range(start, end):
            e, pos = divmod(s, spe)
            if e not in orders:
                orders = {e: batch_order(n_train, B, cfg.seed, e)}
            idx = orders[e][pos][pi * lb:(pi + 1) * lb]
            yield s, trainer.shard_batch(load_batch(train_ds, idx, (cfg.height, cfg.width),
                                                    pool), B)

    losses: list = []
    last_eval: dict = {}
    pending: list = []
    t_first = None
    t0 = time.time()
    bar = None
    if cfg.progress and main_proc:
        from tqdm.auto import tqdm

        bar = tqdm(total=end, initial=start, desc="train", dynamic_ncols=True,
                   file=sys.stderr)

    def flush(step_now: int):
        nonlocal pending
        if not pending:
            return
        host = jax.device_get([m for _, m in pending])
        rows_loss = []
        for (s, _), m in zip(pending, host):
            ok = bool(m["finite"])
            lv = float(m["loss"]) if ok else None
            losses.append((s, lv))
            if ok:
                rows_loss.append(m)
        last = host[-1]
        row = {"step": int(step_now), "epoch": round(step_now / spe, 4),
               "loss": (float(np.mean([float(m["loss"]) for m in rows_loss]))
                        if rows_loss else None),
               "lr": float(last["lr"]),
               "grad_norm": float(last["grad_norm"]) if bool(last["finite"]) else None,
               "nonfinite_skips": int(_to_host(state["nonfinite_skips"])),
               "steps_in_row": len(pending), "finite_steps_in_row": len(rows_loss)}
        for k in sorted(last):
            if k not in ("loss", "lr", "grad_norm", "finite"):
                row[f"loss/{k}"] = (float(np.mean([float(m[k]) for m in rows_loss]))
                                    if rows_loss else None)
        row["time_s"] = round(time.time() - t0, 3)
        logger.log("train", row)
        if bar is not None:
            bar.set_postfix(loss=f"{row['loss']:.4f}" if row["loss"] is not None else "nan",
                            lr=f"{row['lr']:.2e}", skipped=row["nonfinite_skips"])
        pending = []

    def do_eval(step_now: int):
        nonlocal last_eval
        if eval_ds is None or len(eval_ds) == 0:
            return
        res = evaluate(trainer, state, frozen, eval_ds, batch_size=B,
                       hw=(cfg.height, cfg.width), max_frames=cfg.eval_max_frames, pool=pool)
        last_eval = res
        logger.log("eval", {"step": int(step_now), "epoch": round(step_now / spe, 4), **res})

    if cfg.eval_at_start and resumed_from is None:
        do_eval(0)
    prefetch = Prefetcher(produce, cfg.prefetch) if start < end else None
    step_now = start
    try:
        if prefetch is not None:
            for s, batch in prefetch:
                state, metrics = trainer.train_step(state, frozen, batch)
                step_now = s + 1
                pending.append((step_now, metrics))
                if t_first is None:
                    jax.block_until_ready(metrics["loss"])
                    t_first = (time.time(), step_now)
                if bar is not None:
                    bar.update(1)
                epoch_end = step_now % spe == 0
                if step_now % cfg.log_every == 0 or epoch_end or step_now == end:
                    flush(step_now)
                if (cfg.ckpt_every and step_now % cfg.ckpt_every == 0) or \
                        (not cfg.ckpt_every and epoch_end):
                    save(step_now)
                if epoch_end and cfg.eval_every and (step_now // spe) % cfg.eval_every == 0 \
                        and step_now != end:
                    do_eval(step_now)
    except KeyboardInterrupt:
        flush(step_now)
        save(step_now)
        ckpt.close()
        raise
    finally:
        if prefetch is not None:
            prefetch.close()
        if bar is not None:
            bar.close()
    flush(step_now)
    save(step_now)
    ckpt.wait()
    do_eval(step_now)
    elapsed = time.time() - t0
    sps = None
    if t_first is not None and step_now > t_first[1]:
        sps = (step_now - t_first[1]) / max(time.time() - t_first[0] - 0.0, 1e-9)
    summary = {"step": int(step_now), "total_steps": total, "steps_per_epoch": spe,
               "train_frames": n_train, "eval_frames": len(eval_ds) if eval_ds else 0,
               "nonfinite_skips": int(_to_host(state["nonfinite_skips"])),
               "updates": int(_to_host(state["updates"])),
               "resumed_from": resumed_from, "num_devices": trainer.num_devices,
               "num_processes": P_, "elapsed_s": round(elapsed, 3),
               "steps_per_s_after_first": sps, "eval": last_eval, "model": model.name,
               "restore_errors": [list(e) for e in ckpt.restore_errors]}
    for name, ds_ in (("train_ds", train_ds), ("eval_ds", eval_ds)):
        stats = getattr(ds_, "stats", None)
        if stats is not None:
            summary[f"{name}_stats"] = dict(stats)
    if main_proc:
        from singref6d_jax.convert.common import save_npz

        save_npz(out / "scaler.npz", jax.tree.map(_to_host, state["params"]),
                 dict(model.config, train_config=cfg_dict), kind="singref_scaler")
        plot_loss_curve(logger.rows, out / "loss_curve.png")
        _write_json(out / "summary.json", summary)
    ckpt.close()
    pool.shutdown(wait=False)
    return RunResult(state=state, frozen=frozen, losses=losses, eval=last_eval,
                     summary=summary, trainer=trainer)


def main(argv: Sequence[str] | None = None) -> dict:
    """Command-line entry point (``scripts/train.py``): parse flags, :func:`run`, print the
    summary as JSON; returns it."""
    cfg = parse_args(argv)
    res = run(cfg)
    if jax.process_index() == 0:
        print(json.dumps({k: v for k, v in res.summary.items()}, indent=2, sort_keys=True))
    return res.summary
