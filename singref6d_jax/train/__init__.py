"""Token-scaler fine-tuning of SingRef6D's depth model (paper §3.2, appendix "Hyper-parameter
Setting" and "Details of Experimental Setup").

Only the token scalers and the dynamic scale layer are trained; the Depth-Anything-V2
encoder and DPT head are frozen. One concept per module:

============== ===========================================================================
``config``     :class:`TrainConfig` = ``data`` / ``model`` / ``optim`` / ``loss``
               (:class:`~singref6d_jax.losses.DepthLossConfig`) / ``runtime`` groups;
               ``group.field`` keys and ``--group.field`` flags (flat aliases kept)
``partition``  the one freezing path: ``(trainable, frozen)`` by a filter on ``"a/b/c"``
               paths (default: the top-level ``"scaler"`` subtree)
``optim``      warm-up + cosine schedule, AdamW (optax)
``step``       :class:`Trainer`: jitted train / eval steps on a ``"data"`` mesh, the loss
               adapter :func:`depth_loss_fn` (the paper's ``L_depth``)
``data``       datasets (via :func:`singref6d_jax.data.registry.open_dataset`), the seeded
               batch order, batch loading, flip augmentation, :class:`Prefetcher`
``checkpoint`` :class:`Checkpointer` (Orbax, atomic, newest complete step restores)
``logging``    :class:`MetricsLogger`, :class:`StepLog`, :func:`plot_loss_curve`
``evaluation`` depth metrics of a state over a dataset
``spec``       :class:`ModelSpec`, what a model factory gives the trainer
``models``     :func:`singref_model`, :func:`build_model` (and :class:`ModelSpec` re-exported)
``standin``    :func:`tiny_model`, the two-conv smoke-test stand-in (``--model tiny``)
``loop``       :func:`run`: orchestration only
``cli``        :func:`main` (``scripts/train.py``) and :func:`setup_process` (process-wide
               JAX settings: compilation cache, ``jax.distributed``; never done by ``run``)
============== ===========================================================================

The trainer is model-agnostic: ``model_apply(params, rgb) -> depth`` (``params`` the full
nested-dict tree, ``rgb`` uint8 ``[B, H, W, 3]`` RGB, ``depth`` float32 ``[B, H, W]`` metres
at the input resolution), ``loss_fn(pred, batch) -> (scalar, parts)`` and
``trainable_filter(path) -> bool``.

Frozen parameters
-----------------
Only the trainable part of the partitioned tree enters ``jax.grad``, the optimizer
(``optax.adamw``; its state holds moments for the scaler leaves only) and the Orbax
checkpoints; the frozen part is an argument of the jitted step that is never written (it
stays bit-identical) and is rebuilt at start-up from ``model.weights`` (or from
``runtime.seed`` for random weights). This is the masking of the Flax transfer-learning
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
script that does not set it gets. ``--optim.weight_decay 0.001`` reproduces the table. The
decay is decoupled (``p -= lr * wd * p``, as PyTorch's AdamW) and applies to every trainable
leaf (one parameter group, as a PyTorch script that passes ``model.parameters()``).
ClearPose is fine-tuned for 40 epochs in the paper (``--optim.epochs 40``).

Train state, data order and exact resume
----------------------------------------
The train state is a plain dict (:mod:`singref6d_jax.train.step`). Epoch ``e`` visits the
training frames in ``np.random.default_rng([seed, e]).permutation`` order in full batches
(:func:`batch_order`), so the position in the data is a function of ``step`` alone; a
checkpoint stores ``step``, ``updates``, the trainable params, the optimizer state and the
PRNG key (flip augmentation draws from ``fold_in(rng, step)``), so a resumed run reproduces
the uninterrupted run's losses exactly (bit for bit on CPU). A ``KeyboardInterrupt``
checkpoints the last completed step (never a state donated to an unfinished step).

Data parallelism
----------------
One ``jax.sharding.Mesh`` over all devices (of all hosts when ``--runtime.distributed``
makes the entry point call ``jax.distributed.initialize``) with a single ``"data"`` axis:
batches are sharded ``P("data")`` (each host loads only its slice of the global batch),
params and optimizer state are replicated.

Outputs in ``runtime.out_dir``: ``config.json`` (nested ``{group: {field: value}}``),
``metrics.jsonl`` (train and eval rows), ``train_log.csv``, ``eval_log.csv``,
``checkpoints/<step>/``, ``loss_curve.png``, ``scaler.npz`` + ``scaler.json`` (the trained
leaves, flat ``.npz`` + JSON sidecar) and ``summary.json``.
"""

from singref6d_jax.train.checkpoint import Checkpointer
from singref6d_jax.train.cli import main, setup_process
from singref6d_jax.train.config import (DataConfig, ModelConfig, OptimConfig, RuntimeConfig,
                                        TrainConfig, config_from_dict, config_to_dict,
                                        parse_args)
from singref6d_jax.train.data import (BATCH_KEYS, Prefetcher, batch_order, build_datasets,
                                      flip_batch, load_batch)
from singref6d_jax.train.evaluation import evaluate
from singref6d_jax.train.logging import MetricsLogger, StepLog, plot_loss_curve
from singref6d_jax.train.loop import RunResult, run
from singref6d_jax.train.models import ModelSpec, build_model, singref_model
from singref6d_jax.train.optim import make_lr_schedule, make_optimizer
from singref6d_jax.train.partition import default_trainable, merge_params, partition_params
from singref6d_jax.train.standin import tiny_model
from singref6d_jax.train.step import Trainer, depth_loss_fn, make_mesh, make_trainer

__all__ = [
    "TrainConfig", "DataConfig", "ModelConfig", "OptimConfig", "RuntimeConfig",
    "config_to_dict", "config_from_dict", "parse_args", "default_trainable",
    "partition_params", "merge_params", "make_lr_schedule", "make_optimizer",
    "depth_loss_fn", "flip_batch", "ModelSpec", "build_model", "tiny_model",
    "singref_model", "Trainer", "make_trainer", "make_mesh", "BATCH_KEYS", "build_datasets",
    "batch_order", "load_batch", "Prefetcher", "Checkpointer", "MetricsLogger", "StepLog",
    "plot_loss_curve", "evaluate", "RunResult", "run", "setup_process", "main",
]
