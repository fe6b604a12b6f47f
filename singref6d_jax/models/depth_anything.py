"""Depth-Anything-V2 (DINOv2 encoder + DPT head) in Flax, with the official preprocessing.

Public face::

    cfg = get_config("vits", metric=True, max_depth=20.0)      # or load(path)
    params = init(jax.random.PRNGKey(0), cfg)                  # plain nested dict
    depth = apply(params, cfg, x)                              # x: normalised [B, H, W, 3]
    depth = predict_depth(params, cfg, rgb)                    # rgb: uint8 [B?, H, W, 3]
    params, cfg = load("depth_anything_v2_vits.npz")           # `singref6d weights convert`

Outputs and units: ``apply`` returns ``[B, H, W]`` float32 at the network resolution
(``H, W`` multiples of 14); ``predict_depth`` returns ``[B, H0, W0]`` (or ``[H0, W0]``) at the
input image resolution. Metric models return metres; relative models return the
affine-invariant disparity of the official code (larger = closer), unitless.

Where the final output is formed (for a "dynamic scale layer"): the DPT head ends in
``pre = output_conv2_2(...)`` (``[B, 14h, 14w]``, returned as ``features["pre"]``); the
model output is ``act(pre) * cfg.max_depth * output_scale`` with ``act = relu`` for
relative and ``sigmoid`` for metric checkpoints (``max_depth`` is 1 for official relative
checkpoints, 20 indoor / 80 outdoor for metric ones), ``output_scale`` an optional ``[B]``
multiplier (default 1). ``predict_depth`` then resizes to the input size with
align-corners bilinear (linear, so it commutes with the scale).

The head can be modulated without copying it: ``hook(level, x)`` is called on ``F_4`` and
on each fused map ``F'_{l+1}`` before ``refinenet_l``; see :class:`~.dpt.DPTHead`.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any, Callable, Mapping, Optional

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from singref6d_jax.checkpoint import check_exact_keys, flatten_tree, load_npz, unflatten_tree

from .dinov2 import DTYPES, DinoV2, DinoV2Config
from .dpt import DPTHead
from .resample import resize_bilinear_align_corners, resize_cubic_cv2

__all__ = [
    "DepthAnythingConfig", "CONFIGS", "get_config", "DepthAnythingV2", "init", "apply",
    "param_shapes", "preprocess", "preprocess_size", "predict_depth", "load",
    "CHECKPOINT_KIND", "IMAGENET_MEAN", "IMAGENET_STD",
]

CHECKPOINT_KIND = "depth_anything_v2"
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

@dataclass(frozen=True)
class DepthAnythingConfig:
    """Depth-Anything-V2 model configuration (hashable: usable as a static jit argument).

    Attributes:
      encoder: encoder name (``"vits"``, ``"vitb"``, ``"vitl"``, ``"vitg"`` or ``"custom"``).
      embed_dim, depth, num_heads, mlp_ratio, ffn: the DINOv2 encoder (see
        :class:`~.dinov2.DinoV2Config`).
      layer_idx: the 4 encoder blocks feeding the head (vits/vitb ``(2, 5, 8, 11)``, vitl
        ``(4, 11, 17, 23)``, vitg ``(9, 19, 29, 39)``).
      features: DPT fusion width ``C`` (vits 64, vitb 128, vitl 256, vitg 384).
      out_channels: DPT projection widths.
      metric: ``True`` -> sigmoid output times ``max_depth`` metres; ``False`` -> relative
        (ReLU) disparity.
      max_depth: output multiplier (metric: 20 indoor / 80 outdoor; relative: 1).
      pos_interp: ``"offset"`` (official checkpoints) or ``"size"`` (Hugging Face).
      pos_grid, patch_size: pretraining position grid (37) and patch size (14).
      input_size: the preprocessing target of the shorter side (518).
      dtype: compute dtype, ``"float32"`` or ``"bfloat16"`` (params stay float32).
      attn_q_chunk: attention query-chunk rows (speed only; 0 = unchunked).
    """

    encoder: str = "vits"
    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    mlp_ratio: float = 4.0
    ffn: str = "mlp"
    layer_idx: tuple = (2, 5, 8, 11)
    features: int = 64
    out_channels: tuple = (48, 96, 192, 384)
    metric: bool = False
    max_depth: float = 1.0
    pos_interp: str = "offset"
    pos_grid: int = 37
    patch_size: int = 14
    input_size: int = 518
    dtype: str = "float32"
    attn_q_chunk: int = 512

    def __post_init__(self):
        object.__setattr__(self, "layer_idx", tuple(int(i) for i in self.layer_idx))
        object.__setattr__(self, "out_channels", tuple(int(c) for c in self.out_channels))
        object.__setattr__(self, "max_depth", float(self.max_depth))
        object.__setattr__(self, "mlp_ratio", float(self.mlp_ratio))
        object.__setattr__(self, "metric", bool(self.metric))
        li = self.layer_idx
        if (len(li) != 4 or min(li) < 0 or max(li) >= self.depth
                or any(a >= b for a, b in zip(li, li[1:]))):
            raise ValueError(f"DepthAnythingConfig.layer_idx: got {li}, expected 4 increasing block "
                             f"indices in [0, {self.depth})")
        if len(self.out_channels) != 4 or min(self.out_channels) < 1:
            raise ValueError(f"DepthAnythingConfig.out_channels: got {self.out_channels}, expected 4 widths")
        if not isinstance(self.features, int) or self.features < 2 or self.features % 2:
            raise ValueError(f"DepthAnythingConfig.features: got {self.features!r}, expected an even int >= 2")
        if not (self.max_depth > 0 and math.isfinite(self.max_depth)):
            raise ValueError(f"DepthAnythingConfig.max_depth: got {self.max_depth}, expected > 0")
        if not isinstance(self.input_size, int) or self.input_size < self.patch_size:
            raise ValueError(f"DepthAnythingConfig.input_size: got {self.input_size!r}, "
                             f"expected an int >= patch_size={self.patch_size}")
        self.dinov2  # validates the encoder fields  # noqa: B018

    @property
    def dinov2(self) -> DinoV2Config:
        return DinoV2Config(embed_dim=self.embed_dim, depth=self.depth, num_heads=self.num_heads,
                            mlp_ratio=self.mlp_ratio, ffn=self.ffn, patch_size=self.patch_size,
                            pos_grid=self.pos_grid, pos_interp=self.pos_interp, dtype=self.dtype,
                            attn_q_chunk=self.attn_q_chunk)

    def replace(self, **kw) -> "DepthAnythingConfig":
        return dataclasses.replace(self, **kw)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["layer_idx"] = list(self.layer_idx)
        d["out_channels"] = list(self.out_channels)
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "DepthAnythingConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"config: got unknown fields {unknown}, expected a subset of {sorted(names)}")
        return cls(**dict(d))


CONFIGS: dict[str, DepthAnythingConfig] = {
    "vits": DepthAnythingConfig("vits", 384, 12, 6, 4.0, "mlp", (2, 5, 8, 11), 64, (48, 96, 192, 384)),
    "vitb": DepthAnythingConfig("vitb", 768, 12, 12, 4.0, "mlp", (2, 5, 8, 11), 128, (96, 192, 384, 768)),
    "vitl": DepthAnythingConfig("vitl", 1024, 24, 16, 4.0, "mlp", (4, 11, 17, 23), 256,
                                (256, 512, 1024, 1024)),
    "vitg": DepthAnythingConfig("vitg", 1536, 40, 24, 4.0, "swiglu", (9, 19, 29, 39), 384,
                                (1536, 1536, 1536, 1536)),
}


def get_config(encoder: str = "vits", metric: bool = False, max_depth: Optional[float] = None,
               **overrides) -> DepthAnythingConfig:
    """The released configuration of ``encoder`` (relative, or metric with ``max_depth``
    metres -- 20 for the Hypersim/indoor and 80 for the VKITTI/outdoor checkpoints)."""
    if encoder not in CONFIGS:
        raise ValueError(f"encoder: got {encoder!r}, expected one of {sorted(CONFIGS)}")
    if metric and max_depth is None:
        raise ValueError("max_depth: got None for a metric model, expected metres (20 indoor, 80 outdoor)")
    md = float(max_depth) if metric else (1.0 if max_depth is None else float(max_depth))
    return CONFIGS[encoder].replace(metric=bool(metric), max_depth=md, **overrides)


class DepthAnythingV2(nn.Module):
    """DINOv2 encoder (``pretrained``) + DPT head (``depth_head``).

    ``__call__(x, hook=None, return_features=False, output_scale=None)``:
      x: ``[B, H, W, 3]`` ImageNet-normalised RGB (see :func:`preprocess`), ``H, W``
        multiples of 14.
      hook: see :meth:`~.dpt.DPTHead.__call__` (levels 4, 3, 2, 1).
      return_features: also return ``{"encoder": [(tokens [B, h*w, D], cls [B, D]) x 4],
        "F": [F_1..F_4], "F_fused": [F'_1..F'_4], "pre": [B, H, W]}`` (maps NHWC).
      output_scale: optional ``[B]`` multiplier of the final depth.
    Returns: depth ``[B, H, W]`` float32 = ``act(pre) * max_depth * output_scale``.
    """

    cfg: DepthAnythingConfig

    def setup(self):
        cfg = self.cfg
        self.pretrained = DinoV2(cfg.dinov2)
        self.depth_head = DPTHead(cfg.features, cfg.out_channels, "sigmoid" if cfg.metric else "relu",
                                  cfg.patch_size, DTYPES[cfg.dtype])

    def __call__(self, x, hook: Optional[Callable] = None, return_features: bool = False,
                 output_scale=None):
        cfg = self.cfg
        if x.ndim != 4 or x.shape[-1] != 3:
            raise ValueError(f"x: got shape {x.shape}, expected [B, H, W, 3]")
        p = cfg.patch_size
        if x.shape[1] % p or x.shape[2] % p or x.shape[1] == 0 or x.shape[2] == 0:
            raise ValueError(f"x: got spatial size {x.shape[1]}x{x.shape[2]}, "
                             f"expected positive multiples of {p}")
        h, w = x.shape[1] // p, x.shape[2] // p
        enc = self.pretrained(x, cfg.layer_idx)
        out, feats = self.depth_head([t for t, _ in enc], (h, w), hook=hook, return_features=True)
        depth = out * jnp.float32(cfg.max_depth)
        if output_scale is not None:
            output_scale = jnp.asarray(output_scale, jnp.float32)
            if output_scale.shape != (x.shape[0],):
                raise ValueError(f"output_scale: got shape {output_scale.shape}, expected ({x.shape[0]},)")
            depth = depth * output_scale[:, None, None]
        if return_features:
            return depth, {"encoder": enc, **feats}
        return depth


def init(key: jax.Array, cfg: DepthAnythingConfig) -> dict:
    """Random parameters: a plain nested dict ``{"pretrained": ..., "depth_head": ...}``.

    The tree structure is :func:`param_shapes` (an abstract Flax init, no compilation); the
    values are drawn on the host with NumPy, seeded by ``key`` (compiling the threefry init
    of ~240 tensors takes about a minute on a small CPU). Init scheme: kernels
    ``N(0, 1 / fan_in)``, biases and ``mask_token`` zero, LayerNorm scales and LayerScale
    gammas one, ``pos_embed`` ``N(0, 0.02^2)``, ``cls_token`` ``N(0, 1e-12)``. Real use loads
    converted weights (:func:`load`)."""

    shapes = param_shapes(cfg)
    seed = np.asarray(jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key)
                      else key).astype(np.uint32).ravel()
    rng = np.random.default_rng(seed)
    out = {}
    for name in sorted(shapes):
        shape = shapes[name]
        leaf = name.rsplit("/", 1)[-1]
        if leaf in ("bias", "mask_token"):
            v = np.zeros(shape, np.float32)
        elif leaf in ("scale", "gamma"):
            v = np.ones(shape, np.float32)
        elif leaf == "pos_embed":
            v = 0.02 * rng.standard_normal(shape)
        elif leaf == "cls_token":
            v = 1e-6 * rng.standard_normal(shape)
        else:  # kernel [..., in, out]
            fan_in = int(np.prod(shape[:-1]))
            if "resize_layers_0" in name or "resize_layers_1" in name:  # ConvTranspose
                fan_in = shape[-2]
            v = rng.standard_normal(shape) / np.sqrt(fan_in)
        # cast on the host: a float64 -> float32 conversion on the device compiles a program
        # per shape
        out[name] = jnp.asarray(np.asarray(v, np.float32), jnp.float32)
    return unflatten_tree(out)


def param_shapes(cfg: DepthAnythingConfig) -> dict[str, tuple[int, ...]]:
    """Flat ``{"pretrained/blocks_0/attn/qkv/kernel": shape}`` of the parameters of ``cfg``
    (computed abstractly, no arrays are allocated; cached per architecture)."""
    return dict(_param_shapes(cfg.replace(**_SHAPE_FREE, input_size=cfg.patch_size)))


# fields that change no parameter's name or shape, fixed before the shapes are looked up so
# that configs differing only in them share one abstract init: the name, the compute dtype
# and attention chunking, the head count (qkv is one [D, 3D] kernel for any count), the
# position-embedding interpolation, the output activation and range, and (set from the patch
# size above) the preprocessing size
_SHAPE_FREE = dict(encoder="custom", dtype="float32", attn_q_chunk=0, num_heads=1,
                   pos_interp="offset", metric=False, max_depth=1.0)


@functools.lru_cache(maxsize=32)
def _param_shapes(cfg: DepthAnythingConfig) -> dict[str, tuple[int, ...]]:
    x = jnp.zeros((1, 2 * cfg.patch_size, 2 * cfg.patch_size, 3), jnp.float32)
    tree = jax.eval_shape(lambda k: DepthAnythingV2(cfg).init(k, x), jax.random.PRNGKey(0))
    return {k: tuple(v.shape) for k, v in flatten_tree(tree["params"]).items()}


def apply(params: Mapping, cfg: DepthAnythingConfig, x, *, hook: Optional[Callable] = None,
          return_features: bool = False, output_scale=None):
    """Functional :class:`DepthAnythingV2` forward (see there for arguments and returns)."""
    return DepthAnythingV2(cfg).apply({"params": params}, x, hook=hook,
                                      return_features=return_features, output_scale=output_scale)


# --------------------------------------------------------------------------- preprocessing

def preprocess_size(height: int, width: int, input_size: int = 518, multiple: int = 14) -> tuple[int, int]:
    """The official ``Resize(keep_aspect_ratio=True, resize_method="lower_bound",
    ensure_multiple_of=14)`` target ``(H', W')``: both sides at least ``input_size``, the
    aspect kept (the shorter side scaled to ``input_size``), each rounded (half to even) to a
    multiple of ``multiple`` and rounded up when that falls below ``input_size``.
    640x480 (W x H) -> (518, 686)."""
    for name, v in (("height", height), ("width", width), ("input_size", input_size)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
            raise ValueError(f"{name}: got {v!r}, expected a positive int")
    scale_h = input_size / height
    scale_w = input_size / width
    if scale_w > scale_h:
        scale_h = scale_w
    else:
        scale_w = scale_h

    def constrain(x):
        y = int(np.round(x / multiple) * multiple)
        if y < input_size:
            y = int(np.ceil(x / multiple) * multiple)
        return y

    return constrain(scale_h * height), constrain(scale_w * width)


def _check_images(name: str, rgb) -> tuple[bool, tuple[int, ...]]:
    shape = getattr(rgb, "shape", None)
    dtype = getattr(rgb, "dtype", None)
    if shape is None or dtype is None:
        raise ValueError(f"{name}: got {type(rgb).__name__}, expected an array [B, H, W, 3] or [H, W, 3]")
    if len(shape) not in (3, 4) or shape[-1] != 3:
        raise ValueError(f"{name}: got shape {tuple(shape)}, expected [B, H, W, 3] or [H, W, 3] (RGB)")
    if min(shape) == 0:
        raise ValueError(f"{name}: got an empty image array of shape {tuple(shape)}, expected H, W, B >= 1")
    if not (np.dtype(dtype) == np.uint8 or np.issubdtype(np.dtype(dtype), np.floating)):
        raise ValueError(f"{name}: got dtype {np.dtype(dtype)}, expected uint8 (0..255) or float (0..1)")
    return len(shape) == 3, tuple(shape)


def preprocess(rgb, input_size: int = 518) -> jnp.ndarray:
    """Official Depth-Anything-V2 preprocessing (``image2tensor``), jit-able.

    Args:
      rgb: ``[B, H, W, 3]`` or ``[H, W, 3]`` RGB, uint8 (0..255) or float (0..1). (The
        official ``infer_image`` takes OpenCV's BGR and converts; we take RGB.)
      input_size: target of the shorter side (518).

    Returns: ``[B, H', W', 3]`` float32, ``(H', W') = preprocess_size(H, W)``: ``/255``,
    ``cv2.INTER_CUBIC``-equivalent resize, then ``(x - mean) / std`` with ImageNet stats.
    """
    squeeze, shape = _check_images("rgb", rgb)
    x = jnp.asarray(rgb)
    if squeeze:
        x = x[None]
    if x.dtype == jnp.uint8:
        x = x.astype(jnp.float32) / jnp.float32(255.0)
    else:
        x = x.astype(jnp.float32)
    th, tw = preprocess_size(int(x.shape[1]), int(x.shape[2]), input_size)
    x = resize_cubic_cv2(x, (th, tw))
    mean = jnp.asarray(IMAGENET_MEAN, jnp.float32)
    std = jnp.asarray(IMAGENET_STD, jnp.float32)
    return (x - mean) / std


def predict_at_image_size(forward: Callable, rgb, input_size: int) -> jax.Array:
    """The official ``infer_image`` around any depth network (traceable): :func:`preprocess`
    ``rgb`` ``[B, H, W, 3]``, ``forward(x)`` -> ``[B, h, w]``, then align-corners bilinear
    back to ``[B, H, W]`` (used by this module's and ``singref_depth``'s ``predict_depth``)."""
    depth = forward(preprocess(rgb, input_size))
    return resize_bilinear_align_corners(depth[..., None], (rgb.shape[1], rgb.shape[2]))[..., 0]


def _predict_impl(params, rgb, output_scale, *, cfg: DepthAnythingConfig, input_size: int):
    return predict_at_image_size(lambda x: apply(params, cfg, x, output_scale=output_scale),
                                 rgb, input_size)


_predict_jit = jax.jit(_predict_impl, static_argnames=("cfg", "input_size"))


def predict_depth(params: Mapping, cfg: DepthAnythingConfig, rgb, *, input_size: Optional[int] = None,
                  output_scale=None) -> jax.Array:
    """Depth for RGB images at their own resolution (jitted; traced once per shape/config).

    Args:
      params: parameters of ``cfg`` (from :func:`init` or :func:`load`).
      cfg: model configuration (static).
      rgb: ``[B, H, W, 3]`` or ``[H, W, 3]`` RGB, uint8 (0..255) or float (0..1).
      input_size: network input target of the shorter side (default ``cfg.input_size``).
      output_scale: optional ``[B]`` multiplier of the depth (e.g. a dynamic scale).

    Returns:
      ``[B, H, W]`` (or ``[H, W]``) float32: metres for metric configs, relative disparity
      otherwise. Equals the official ``infer_image`` (preprocess, forward, align-corners
      bilinear back to ``H x W``).
    """
    squeeze, shape = _check_images("rgb", rgb)
    input_size = cfg.input_size if input_size is None else input_size
    if not isinstance(input_size, int) or input_size < cfg.patch_size:
        raise ValueError(f"input_size: got {input_size!r}, expected an int >= {cfg.patch_size}")
    x = jnp.asarray(rgb)
    if squeeze:
        x = x[None]
    if output_scale is not None:
        output_scale = jnp.asarray(output_scale, jnp.float32)
        if output_scale.shape != (x.shape[0],):
            raise ValueError(f"output_scale: got shape {output_scale.shape}, expected ({x.shape[0]},)")
    depth = _predict_jit(params, x, output_scale, cfg=cfg, input_size=int(input_size))
    return depth[0] if squeeze else depth


def load(path) -> tuple[dict, DepthAnythingConfig]:
    """Load converted weights (``singref6d weights convert`` / ``scripts/convert_weights.py
    depth``: ``.npz`` + ``.json`` sidecar). Returns ``(params, cfg)``.

    Raises ``FileNotFoundError`` (a file missing), :class:`~singref6d_jax.checkpoint.CheckpointFileError`
    (a truncated ``.npz`` or corrupt sidecar), ``CheckpointMismatchError`` (a ``ValueError``)
    listing missing / unexpected / mis-shaped keys, ``ValueError`` for a sidecar of another
    model. Each message names the file."""
    tree, config = load_npz(path, kind=CHECKPOINT_KIND, what="Depth-Anything-V2 weights")
    cfg = DepthAnythingConfig.from_dict(config)
    flat = flatten_tree(tree)
    check_exact_keys(param_shapes(cfg), {k: v.shape for k, v in flat.items()}, f"{path}")
    params = unflatten_tree({k: jnp.asarray(v, jnp.float32) for k, v in flat.items()})
    return params, cfg


