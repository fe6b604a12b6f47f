"""Model factories for the trainer: :func:`singref_model` (SingRef6D's depth model) and
:func:`build_model` (the model a :class:`TrainConfig` names), each giving a
:class:`ModelSpec` (``apply``, ``params``, trainable filter, name, exportable config;
defined in :mod:`.spec`, re-exported here).

``apply(params, rgb) -> depth``: ``params`` the full nested-dict tree, ``rgb`` uint8
``[B, H, W, 3]`` (RGB), ``depth`` float32 ``[B, H, W]`` metres at the input resolution
(the model does its own preprocessing).
"""

from __future__ import annotations

import dataclasses
import warnings
from typing import Mapping

import jax

from singref6d_jax.train.config import ModelConfig, TrainConfig
from singref6d_jax.train.spec import ModelSpec

__all__ = ["ModelSpec", "singref_model", "build_model"]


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
                     # the architecture, in float32 (the compute dtype is a run setting)
                     config={"model": "singref",
                             "depth": mcfg.depth.replace(dtype="float32").to_dict(),
                             "scaler": dataclasses.asdict(mcfg.scaler),
                             "use_token_scaler": mcfg.use_token_scaler,
                             "use_dynamic_scale": mcfg.use_dynamic_scale,
                             "input_size": size})


def _singref_model(mc: ModelConfig, key: jax.Array) -> ModelSpec:
    """SingRefDepth for ``mc``: the metric DAv2 head with ``max_depth = mc.max_depth``
    (paper: 19.0), the architecture of ``mc.weights`` (converted with
    ``scripts/convert_weights.py``) or of ``mc.encoder`` with random weights."""
    from singref6d_jax.models import depth_anything as dav2
    from singref6d_jax.models import singref_depth as sd

    depth_params = None
    if mc.weights:
        from singref6d_jax.weights import resolve_weights

        # a converted .npz, an official file, a registry name or hf://...
        path = resolve_weights(mc.weights, "depth", what="weights")
        depth_params, dcfg = dav2.load(path)
        if not dcfg.metric:
            warnings.warn(f"weights {path}: a relative (disparity) DAv2 checkpoint; training "
                          "it with the metric head (sigmoid x max_depth)", RuntimeWarning)
        dcfg = dcfg.replace(metric=True, max_depth=float(mc.max_depth))
    else:
        dcfg = dav2.get_config(mc.encoder, metric=True, max_depth=float(mc.max_depth))
    from singref6d_jax import precision

    dcfg = dcfg.replace(dtype=precision.resolve(mc.precision))
    return singref_model(sd.SingRefDepthConfig(depth=dcfg), key, depth_params=depth_params,
                         input_size=mc.input_size)


def build_model(cfg: TrainConfig, key: jax.Array | None = None) -> ModelSpec:
    """The :class:`ModelSpec` named by ``cfg.model.name`` (params from ``key`` or
    ``cfg.runtime.seed``): ``"singref"`` (:func:`singref_model`) or ``"tiny"``
    (:func:`singref6d_jax.train.standin.tiny_model`)."""
    if not isinstance(cfg, TrainConfig):
        raise ValueError(f"cfg: got {type(cfg).__name__}, expected TrainConfig")
    key = jax.random.PRNGKey(cfg.runtime.seed) if key is None else key
    if cfg.model.name == "tiny":
        from singref6d_jax.train.standin import tiny_model

        return tiny_model(key)
    return _singref_model(cfg.model, key)
