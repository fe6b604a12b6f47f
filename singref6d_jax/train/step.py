"""The jitted train and eval steps over a data-parallel mesh (:class:`Trainer`).

Train state: a plain dict ``{"step": int32 (batches consumed), "updates": int32 (optimizer
updates applied), "params": trainable tree, "opt_state": optax state, "rng": uint32 [2]
PRNG key, "nonfinite_skips": int32}``. NaN/Inf guard: a step whose loss or gradient is not
finite leaves ``params``/``opt_state``/``updates`` unchanged and increments
``nonfinite_skips``; ``step`` still advances (the batch is consumed). Flip augmentation
draws from ``fold_in(rng, step)``, so a resumed run reproduces the uninterrupted one.

Data parallelism: one :class:`jax.sharding.Mesh` with a single ``"data"`` axis; batches
are ``NamedSharding(mesh, P("data"))`` (each process contributes its slice through
``jax.make_array_from_process_local_data``), params and optimizer state are replicated
(``P()``). The losses are batch-level means, so N devices compute the same global-batch
gradient as one (up to float summation order). On accelerators the train state is donated
to the step (its input buffers are invalid afterwards).

Trace counts: ``trainer.train_step._cache_size()`` is the number of compiled programs
(one per batch shape); tests check it, the library keeps no counters.
"""

from __future__ import annotations

from typing import Callable, Mapping

import numpy as np

import jax
import jax.numpy as jnp
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from singref6d_jax.losses import DepthLossConfig, total_depth_loss
from singref6d_jax.metrics.depth import D_MAX, D_MIN
from singref6d_jax.sharding import make_mesh, to_host  # noqa: F401  (re-exported)
from singref6d_jax.train.config import TrainConfig
from singref6d_jax.train.data import flip_batch
from singref6d_jax.train.optim import make_optimizer
from singref6d_jax.train.partition import as_filter, merge_params, partition_params

__all__ = ["depth_loss_fn", "make_mesh", "Trainer", "make_trainer", "to_host"]

_AUGMENT_STREAM = 0x61756721  # fold_in tag of the augmentation PRNG stream ("aug!")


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


class Trainer:
    """Jitted train / eval steps over a data-parallel mesh. Build with :func:`make_trainer`.

    Attributes:
      mesh, optimizer, schedule; ``train_step(state, frozen, batch) -> (state, metrics)``
      and ``eval_step(trainable, frozen, batch) -> {"all": metrics, "obj": metrics}``
      (jitted; ``batch`` sharded by :meth:`shard_batch`).
    """

    def __init__(self, model_apply: Callable, loss_fn: Callable, trainable_filter,
                 optimizer: optax.GradientTransformation, schedule: Callable, *, mesh: Mesh,
                 flip: bool = False, d_min: float = D_MIN, d_max: float = D_MAX):
        self.model_apply = model_apply
        self.loss_fn = loss_fn
        self.trainable_filter = as_filter(trainable_filter)
        self.optimizer = optimizer
        self.schedule = schedule
        self.mesh = mesh
        self.flip = bool(flip)
        self.d_min, self.d_max = float(d_min), float(d_max)
        self.replicated = NamedSharding(mesh, P())
        self.data_sharding = NamedSharding(mesh, P("data"))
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
        ``depth_loss_fn(cfg.loss)``.
      trainable_filter: callable on ``"/"`` paths or regex; default ``scaler`` subtree.
      cfg: :class:`TrainConfig`. steps_per_epoch: batches per epoch (for the schedule).
      mesh: data mesh (default :func:`make_mesh` ``(cfg.runtime.num_devices)``).
    """
    if not isinstance(cfg, TrainConfig):
        raise ValueError(f"cfg: got {type(cfg).__name__}, expected TrainConfig")
    if not callable(model_apply):
        raise ValueError(f"model_apply: got {type(model_apply).__name__}, expected a callable")
    mesh = make_mesh(cfg.runtime.num_devices) if mesh is None else mesh
    n = mesh.devices.size
    if cfg.optim.batch_size % n:
        raise ValueError(f"optim.batch_size: got {cfg.optim.batch_size}, expected a multiple "
                         f"of the {n} devices of the data mesh")
    tx, sched = make_optimizer(cfg.optim, steps_per_epoch)
    loss_fn = depth_loss_fn(cfg.loss) if loss_fn is None else loss_fn
    return Trainer(model_apply, loss_fn, trainable_filter, tx, sched, mesh=mesh,
                   flip=cfg.data.flip, d_min=cfg.data.d_min, d_max=cfg.data.d_max)


