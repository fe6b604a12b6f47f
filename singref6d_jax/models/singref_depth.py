"""SingRef6D's depth model: a frozen Depth-Anything-V2 modulated by four token scalers and
a dynamic scale layer (§3.2, appendix "Details of Depth Estimation"), plus the optional
raw-depth prior (appendix "Optional Depth Prior").

Public face::

    cfg = SingRefDepthConfig()                              # DAv2 config + scaler config
    params = init(key, cfg, depth_params=converted_dav2)    # {"depth": .., "scaler": ..}
    depth = apply(params, cfg, x)                           # x: normalised [B, H, W, 3]
    depth = predict_depth(params, cfg, rgb_uint8)           # [B?, H0, W0] metres
    depth, used = predict_depth(params, cfg, rgb, depth_prior=raw)   # with the prior
    labels = param_labels(params)                           # "trainable" / "frozen"

Forward (``x [B, H, W, 3]``, ``H, W`` multiples of 14; ``C`` = ``cfg.depth.features``)::

    F'_4 = refinenet4(Scaler_4(F_4)),  F'_l = refinenet_l(Scaler_l(F'_{l+1}), F_l)
    D    = DAv2 output (metric: sigmoid(pre) * max_depth, metres)
    s_a  = Linear(sum_i gamma_i mean_hw(F'_i))     [B]      (use_dynamic_scale)
    D_hat = D * s_a

The scalers run through the DAv2 head's ``hook``; see :mod:`.token_scaler` for their
structure, their placement and the reading of the paper. At initialisation every scaler is
exactly the identity and ``s_a == 1``, so the model is bit-identical to the vanilla DAv2.

Parameters are a plain dict ``{"depth": <DAv2 params, as depth_anything.init /
load>, "scaler": {"level_1".."level_4", "scale_layer"}}``. Only ``"scaler"`` is
trained: :func:`apply` wraps ``params["depth"]`` in ``stop_gradient`` by default
(``freeze_depth=True``) and :func:`param_labels` gives the labels for
``optax.multi_transform``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from singref6d_jax.checkpoint import check_exact_keys, plain_tree, shape_tree

from . import depth_anything as dav2
from .depth_anything import DepthAnythingConfig, DepthAnythingV2
from .token_scaler import ScalerBank, TokenScalerConfig, scaling_ratio

__all__ = [
    "DepthPriorConfig",
    "SingRefDepthConfig",
    "SingRefDepth",
    "init",
    "apply",
    "apply_jit",
    "predict_depth",
    "apply_depth_prior",
    "param_labels",
    "count_params",
    "scaler_diagnostics",
    "PAPER_MAX_DEPTH",
]

#: The paper's "Depth-Anything depth scale" (metres): ``max_depth`` of the metric DAv2 head
#: SingRef6D fine-tunes (the default of :class:`SingRefDepthConfig`; the training default).
PAPER_MAX_DEPTH = 19.0


@dataclass(frozen=True)
class DepthPriorConfig:
    """Optional raw-depth prior (appendix "Optional Depth Prior").

    Attributes:
      min_valid_pixels: fewer valid (``> 0``, finite) raw pixels than this -> fall back.
      min_valid_fraction: fewer than this share of the image valid -> fall back.
      pred_kind: what the prediction is: ``"depth"`` (larger = farther, e.g. a metric
        model) or ``"disparity"`` (larger = closer, the relative DAv2 output); ``"auto"``
        picks ``"depth"`` for metric DAv2 configs and ``"disparity"`` otherwise.
      eps: smallest usable range of the normalised prediction / raw depth (metres).
    """

    min_valid_pixels: int = 64
    min_valid_fraction: float = 0.01
    pred_kind: str = "auto"
    eps: float = 1e-6

    def __post_init__(self):
        if not isinstance(self.min_valid_pixels, int) or self.min_valid_pixels < 2:
            raise ValueError(f"min_valid_pixels: got {self.min_valid_pixels!r}, expected an "
                             "int >= 2 (a min and a max)")
        if not 0.0 <= self.min_valid_fraction <= 1.0:
            raise ValueError(f"min_valid_fraction: got {self.min_valid_fraction!r}, expected "
                             "a fraction in [0, 1]")
        if self.pred_kind not in ("auto", "depth", "disparity"):
            raise ValueError(f"pred_kind: got {self.pred_kind!r}, expected 'auto', 'depth' "
                             "or 'disparity'")
        if not self.eps > 0:
            raise ValueError(f"eps: got {self.eps!r}, expected > 0")


@dataclass(frozen=True)
class SingRefDepthConfig:
    """The depth model of SingRef6D.

    Attributes:
      depth: the Depth-Anything-V2 configuration (default: vits, metric head, the paper's
        "Depth-Anything depth scale" 19.0 as ``max_depth``).
      scaler: the token-scaler / dynamic-scale-layer hyper-parameters.
      use_token_scaler: insert the four scalers (``False``: the paper's "dynamic scale layer
        only" ablation).
      use_dynamic_scale: multiply the output by ``s_a`` (``False``: ablation row I).
      prior: the optional raw-depth prior.
    """

    depth: DepthAnythingConfig = dav2.get_config("vits", metric=True, max_depth=PAPER_MAX_DEPTH)
    scaler: TokenScalerConfig = TokenScalerConfig()
    use_token_scaler: bool = True
    use_dynamic_scale: bool = True
    prior: DepthPriorConfig = DepthPriorConfig()

    def __post_init__(self):
        for name, typ in (("depth", DepthAnythingConfig), ("scaler", TokenScalerConfig),
                          ("prior", DepthPriorConfig)):
            if not isinstance(getattr(self, name), typ):
                raise ValueError(f"{name}: got {type(getattr(self, name)).__name__}, "
                                 f"expected {typ.__name__}")
        for name in ("use_token_scaler", "use_dynamic_scale"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}: got {getattr(self, name)!r}, expected a bool")

    def replace(self, **kw) -> "SingRefDepthConfig":
        return dataclasses.replace(self, **kw)


class SingRefDepth(nn.Module):
    """DAv2 (``depth``) + :class:`~.token_scaler.ScalerBank` (``scaler``).

    ``__call__(x, return_aux=False)``:
      x: ``[B, H, W, 3]`` ImageNet-normalised RGB, ``H, W`` multiples of 14.
    Returns ``D_hat [B, H, W]`` (metres for metric configs) and, with ``return_aux``, a dict
    ``{"s_a": [B] or None, "depth_unscaled": [B, H, W], "scaler_in": {level: map},
    "scaler_out": {level: map}, "F": [..], "F_fused": [..]}`` (maps NHWC).
    """

    cfg: SingRefDepthConfig

    def setup(self):
        cfg = self.cfg
        self.depth = DepthAnythingV2(cfg.depth)
        # one precision knob: the scalers compute in the DAv2 compute dtype
        self.scaler = ScalerBank(cfg.depth.features, cfg.scaler, cfg.use_dynamic_scale,
                                 cfg.depth.dtype)

    def __call__(self, x, return_aux: bool = False):
        cfg = self.cfg
        scaler_in: dict[int, jax.Array] = {}
        scaler_out: dict[int, jax.Array] = {}

        def hook(level, f):
            y = self.scaler.scale_level(level, f)
            scaler_in[level], scaler_out[level] = f, y
            return y

        depth, feats = self.depth(x, hook=hook if cfg.use_token_scaler else None,
                                  return_features=True)
        s_a = None
        out = depth
        if cfg.use_dynamic_scale:
            s_a = self.scaler.dynamic_scale(feats["F_fused"])
            out = depth * s_a[:, None, None].astype(depth.dtype)
        if not return_aux:
            return out
        aux = {"s_a": s_a, "depth_unscaled": depth, "scaler_in": scaler_in,
               "scaler_out": scaler_out, "F": feats["F"], "F_fused": feats["F_fused"]}
        return out, aux


def _check_cfg(cfg):
    if not isinstance(cfg, SingRefDepthConfig):
        raise ValueError(f"cfg: got {type(cfg).__name__}, expected SingRefDepthConfig")


def _init_scaler(key, cfg: SingRefDepthConfig) -> dict:
    """Parameters of the :class:`~.token_scaler.ScalerBank` alone (no DAv2 forward)."""
    C = cfg.depth.features
    bank = ScalerBank(C, cfg.scaler, cfg.use_dynamic_scale)
    x = jnp.zeros((1, 2, 2, C), jnp.float32)
    if cfg.use_token_scaler:
        variables = bank.init(key, [x] * 4)
    elif cfg.use_dynamic_scale:
        variables = bank.init(key, [x] * 4, method=ScalerBank.dynamic_scale)
    else:
        return {}
    return plain_tree(variables["params"])


_init_scaler_jit = jax.jit(_init_scaler, static_argnames=("cfg",))


def _init_scaler_params(key, cfg: SingRefDepthConfig) -> dict:
    """:func:`_init_scaler`, compiled once per scaler architecture: the program reads only
    the DAv2 fusion width, the scaler config and the two switches, so configs that differ
    elsewhere (the DAv2 encoder, head, dtype, the prior) share it."""
    arch = SingRefDepthConfig(depth=dav2.DepthAnythingConfig(features=cfg.depth.features),
                              scaler=cfg.scaler, use_token_scaler=cfg.use_token_scaler,
                              use_dynamic_scale=cfg.use_dynamic_scale)
    return _init_scaler_jit(key, arch)


def _init_all(key, cfg: SingRefDepthConfig) -> dict:
    k_depth, k_scaler = jax.random.split(key)
    return {"depth": dav2.init(k_depth, cfg.depth), "scaler": _init_scaler_params(k_scaler, cfg)}


def init(key: jax.Array, cfg: SingRefDepthConfig, depth_params: Optional[Mapping] = None) -> dict:
    """Parameters ``{"depth": .., "scaler": ..}`` (plain nested dicts, float32).

    Args:
      key: PRNG key (split into a DAv2 key and a scaler key).
      cfg: the model configuration.
      depth_params: pretrained DAv2 parameters of ``cfg.depth`` (e.g. from
        :func:`~.depth_anything.load`); ``None`` -> random DAv2 weights. Their
        layout is checked exactly (``CheckpointMismatchError``, a ``ValueError``, lists the
        differences).
    Returns:
      the parameter dict; ``"scaler"`` holds ``level_1..level_4`` (when
      ``use_token_scaler``) and ``scale_layer`` (when ``use_dynamic_scale``); the scaler
      part is the same for a given ``key`` whether or not ``depth_params`` is given.
    """
    _check_cfg(cfg)
    if depth_params is None:
        return _init_all(key, cfg)
    check_exact_keys(dav2.param_shapes(cfg.depth), shape_tree(depth_params), "depth_params")
    _, k_scaler = jax.random.split(key)
    return {"depth": plain_tree(depth_params), "scaler": _init_scaler_params(k_scaler, cfg)}


def _check_params(params, cfg):
    if not isinstance(params, Mapping) or set(params) != {"depth", "scaler"}:
        got = sorted(params) if isinstance(params, Mapping) else type(params).__name__
        raise ValueError(f"params: got {got}, expected a dict with keys ['depth', 'scaler']")


def apply(params: Mapping, cfg: SingRefDepthConfig, x, return_aux: bool = False,
          freeze_depth: bool = True):
    """Forward pass at the network resolution.

    Args:
      params: ``{"depth": .., "scaler": ..}``.
      cfg: the model configuration (static).
      x: ``[B, H, W, 3]`` ImageNet-normalised RGB (see
        :func:`~.depth_anything.preprocess`), ``H, W`` multiples of 14.
      return_aux: also return the auxiliary dict of :class:`SingRefDepth`.
      freeze_depth: ``stop_gradient`` on ``params["depth"]`` (the paper trains only the
        scalers); gradients w.r.t. the DAv2 weights are then exactly zero.
    Returns:
      ``D_hat [B, H, W]`` float32 (metres for metric DAv2 configs), or ``(D_hat, aux)``.
    """
    _check_cfg(cfg)
    _check_params(params, cfg)
    x = jnp.asarray(x)
    if x.ndim != 4 or x.shape[-1] != 3:
        raise ValueError(f"x: got shape {x.shape}, expected [B, H, W, 3]")
    depth_p = jax.lax.stop_gradient(params["depth"]) if freeze_depth else params["depth"]
    variables = {"params": {"depth": depth_p, **({"scaler": params["scaler"]}
                                                 if params["scaler"] else {})}}
    return SingRefDepth(cfg).apply(variables, x.astype(jnp.float32), return_aux=return_aux)


#: ``jax.jit`` of :func:`apply` (``cfg``, ``return_aux``, ``freeze_depth`` static).
apply_jit = jax.jit(apply, static_argnames=("cfg", "return_aux", "freeze_depth"))


# --------------------------------------------------------------------------- depth prior


def apply_depth_prior(pred, raw, *, pred_kind: str = "depth", min_valid_pixels: int = 64,
                      min_valid_fraction: float = 0.01, eps: float = 1e-6):
    """Refine a prediction with the global range of a raw sensor depth (jit-able).

    The paper's formula, with ``n = norm(.)`` the min-max normalisation to ``[0, 1]`` over
    the whole image and ``d_min, d_max`` the min / max of the *valid* (``> 0``, finite) raw
    depth::

        D_s = 1 / ( n * (1/d_min - 1/d_max) + 1/d_max )

    i.e. ``n`` is interpolated linearly in inverse depth, ``n = 1`` -> ``d_min`` and
    ``n = 0`` -> ``d_max``. Our reading: ``n`` must therefore be a normalised *disparity*
    (larger = closer). For ``pred_kind="disparity"`` (the relative DAv2 output) ``n =
    norm(pred)`` literally; for ``pred_kind="depth"`` (metric output, larger = farther)
    ``n = norm(1 / pred)``, which recovers the true depth exactly when ``pred`` is correct
    up to a global scale and the raw range is correct. Applying ``norm(pred)`` to a depth
    map literally would invert near and far.

    Fallback: an image whose raw depth has fewer than ``min_valid_pixels`` valid pixels or
    a valid share below ``min_valid_fraction``, a degenerate raw range (``d_max - d_min <=
    eps``) or a constant prediction keeps ``pred`` unchanged and reports ``False``.

    Args:
      pred: ``[B, H, W]`` or ``[H, W]`` prediction (metres for ``"depth"``; unitless,
        ``>= 0`` for ``"disparity"``).
      raw: same shape, raw sensor depth in metres, ``0`` (or non-finite) = invalid.
      pred_kind: ``"depth"`` or ``"disparity"`` (static).
      min_valid_pixels, min_valid_fraction, eps: static, see above.
    Returns:
      ``(D_s, used)``: refined depth (same shape as ``pred``, metres where ``used``) and a
      bool ``[B]`` (or scalar) flag telling whether the prior was applied.
    """
    if pred_kind not in ("depth", "disparity"):
        raise ValueError(f"pred_kind: got {pred_kind!r}, expected 'depth' or 'disparity'")
    pred = jnp.asarray(pred)
    raw = jnp.asarray(raw)
    if pred.ndim not in (2, 3):
        raise ValueError(f"pred: got shape {pred.shape}, expected [B, H, W] or [H, W]")
    if raw.shape != pred.shape:
        raise ValueError(f"raw: got shape {raw.shape}, expected {pred.shape} (the shape of "
                         "pred)")
    if not jnp.issubdtype(pred.dtype, jnp.floating):
        raise ValueError(f"pred: got dtype {pred.dtype}, expected a floating dtype")
    if not (jnp.issubdtype(raw.dtype, jnp.floating) or jnp.issubdtype(raw.dtype, jnp.integer)):
        raise ValueError(f"raw: got dtype {raw.dtype}, expected a real numeric dtype (metres)")
    squeeze = pred.ndim == 2
    if squeeze:
        pred, raw = pred[None], raw[None]
    p = pred.astype(jnp.float32)
    r = raw.astype(jnp.float32)
    valid = jnp.isfinite(r) & (r > 0)
    n_valid = jnp.sum(valid, axis=(1, 2))
    big = jnp.float32(np.finfo(np.float32).max)
    d_min = jnp.min(jnp.where(valid, r, big), axis=(1, 2))
    d_max = jnp.max(jnp.where(valid, r, 0.0), axis=(1, 2))
    if pred_kind == "depth":
        q = 1.0 / jnp.maximum(p, eps)
    else:
        q = p
    q_min = jnp.min(q, axis=(1, 2))
    q_max = jnp.max(q, axis=(1, 2))
    q_rng = q_max - q_min
    H, W = p.shape[1:]
    ok = ((n_valid >= min_valid_pixels) & (n_valid >= min_valid_fraction * H * W)
          & (d_max - d_min > eps) & (d_min > 0) & (q_rng > eps)
          & jnp.all(jnp.isfinite(p), axis=(1, 2)))
    okb = ok[:, None, None]
    n = (q - q_min[:, None, None]) / jnp.where(okb, q_rng[:, None, None], 1.0)
    inv_min = 1.0 / jnp.where(ok, d_min, 1.0)[:, None, None]
    inv_max = 1.0 / jnp.where(ok, d_max, 1.0)[:, None, None]
    d_s = 1.0 / (n * (inv_min - inv_max) + inv_max)
    out = jnp.where(okb, d_s, p).astype(pred.dtype)
    return (out[0], ok[0]) if squeeze else (out, ok)


# --------------------------------------------------------------------------- prediction


def _predict_impl(params, rgb, raw, *, cfg: SingRefDepthConfig, input_size: int):
    depth = dav2.predict_at_image_size(lambda x: apply(params, cfg, x), rgb, input_size)
    if raw is None:
        return depth
    kind = cfg.prior.pred_kind
    if kind == "auto":
        kind = "depth" if cfg.depth.metric else "disparity"
    return apply_depth_prior(depth, raw, pred_kind=kind,
                             min_valid_pixels=cfg.prior.min_valid_pixels,
                             min_valid_fraction=cfg.prior.min_valid_fraction,
                             eps=cfg.prior.eps)


_predict_jit = jax.jit(_predict_impl, static_argnames=("cfg", "input_size"))


def predict_depth_traced(params: Mapping, cfg: SingRefDepthConfig, rgb, depth_prior=None):
    """Traceable :func:`predict_depth` for use inside a caller's ``jit`` (no host checks).

    ``rgb`` ``[B, H, W, 3]`` uint8 (0..255) or float (0..1); ``depth_prior`` ``[B, H, W]`` metres
    or None. Always returns ``(depth [B, H, W], used_prior [B] bool)``.
    """
    out = _predict_impl(params, rgb, depth_prior, cfg=cfg, input_size=cfg.depth.input_size)
    if depth_prior is None:
        return out, jnp.zeros(rgb.shape[:1], bool)
    return out


def predict_depth(params: Mapping, cfg: SingRefDepthConfig, rgb, depth_prior=None, *,
                  input_size: Optional[int] = None):
    """Depth for RGB images at their own resolution (jitted; traced once per shape/config).

    Mirrors :func:`~.depth_anything.predict_depth`: official DAv2 preprocessing (resize so
    the shorter side is ``input_size`` = 518, multiples of 14, cubic, ImageNet
    normalisation), the scaled model, then align-corners bilinear back to ``H x W``.

    Args:
      params: ``{"depth": .., "scaler": ..}``.
      cfg: the model configuration (static).
      rgb: ``[B, H, W, 3]`` or ``[H, W, 3]`` RGB, uint8 (0..255) or float (0..1).
      depth_prior: optional raw depth ``[B, H, W]`` / ``[H, W]`` (metres, 0 = invalid) at the
        image resolution; see :func:`apply_depth_prior` (settings from ``cfg.prior``).
      input_size: network target of the shorter side (default ``cfg.depth.input_size``).
    Returns:
      ``[B, H, W]`` (or ``[H, W]``) float32 metres (metric configs); with ``depth_prior``,
      ``(depth, used_prior)`` where ``used_prior`` is bool ``[B]`` (or a scalar) and
      ``depth`` is the un-refined prediction where it is ``False``.
    """
    _check_cfg(cfg)
    _check_params(params, cfg)
    squeeze, _ = dav2._check_images("rgb", rgb)
    input_size = cfg.depth.input_size if input_size is None else input_size
    if not isinstance(input_size, int) or input_size < cfg.depth.patch_size:
        raise ValueError(f"input_size: got {input_size!r}, expected an int >= "
                         f"{cfg.depth.patch_size}")
    x = jnp.asarray(rgb)
    if squeeze:
        x = x[None]
    raw = None
    if depth_prior is not None:
        raw = jnp.asarray(depth_prior)
        if squeeze and raw.ndim == 2:
            raw = raw[None]
        if raw.shape != x.shape[:3]:
            raise ValueError(f"depth_prior: got shape {tuple(np.shape(depth_prior))}, expected "
                             f"{tuple(x.shape[:3]) if not squeeze else tuple(x.shape[1:3])} "
                             "(the image's [B,] H, W)")
    out = _predict_jit(params, x, raw, cfg=cfg, input_size=int(input_size))
    if raw is None:
        return out[0] if squeeze else out
    depth, used = out
    return (depth[0], used[0]) if squeeze else (depth, used)


# --------------------------------------------------------------------------- training aids


def param_labels(params: Mapping) -> dict:
    """``"trainable"`` for every leaf under ``params["scaler"]``, ``"frozen"`` under
    ``params["depth"]`` (for ``optax.multi_transform``)."""
    _check_params(params, None)
    return {"depth": jax.tree_util.tree_map(lambda _: "frozen", params["depth"]),
            "scaler": jax.tree_util.tree_map(lambda _: "trainable", params["scaler"])}


def _count(tree) -> int:
    return int(sum(int(np.prod(l.shape)) for l in jax.tree_util.tree_leaves(tree)))


def count_params(cfg: SingRefDepthConfig) -> dict:
    """Parameter counts (abstract evaluation, nothing is allocated).

    Returns ``{"depth": frozen DAv2 params, "scaler_levels": {"level_1": n, ..},
    "scale_layer": n, "trainable": all scaler params, "ratio": trainable / depth}``.
    """
    _check_cfg(cfg)
    sc = jax.eval_shape(lambda k: _init_scaler(k, cfg), jax.random.PRNGKey(0))
    n_depth = int(sum(int(np.prod(s)) for s in dav2.param_shapes(cfg.depth).values()))
    levels = {k: _count(v) for k, v in sc.items() if k.startswith("level_")}
    out = {"depth": n_depth, "scaler_levels": levels,
           "scale_layer": _count(sc.get("scale_layer", {})), "trainable": _count(sc)}
    out["ratio"] = out["trainable"] / out["depth"]
    return out


def _ratios(scaler_in, scaler_out):
    return {lvl: scaling_ratio(scaler_in[lvl], scaler_out[lvl]) for lvl in scaler_in}


_ratios_jit = jax.jit(_ratios)


def scaler_diagnostics(params: Mapping, cfg: SingRefDepthConfig, x) -> dict:
    """"Scaled F / F" per level (see :func:`~.token_scaler.scaling_ratio`).

    Args:
      params, cfg: as :func:`apply`; x: normalised ``[B, H, W, 3]``.
    Returns:
      ``{level: {"mean_abs_ratio", "gain", "rel_change"}}`` for the levels with a scaler,
      plus ``"s_a"`` (``[B]`` or ``None``). Runs the jitted :data:`apply_jit`.
    """
    _, aux = apply_jit(params, cfg, x, return_aux=True)
    out: dict[Any, Any] = dict(_ratios_jit(aux["scaler_in"], aux["scaler_out"]))
    out["s_a"] = aux["s_a"]
    return out
