"""Depth-aware feature fusion for LoFTR (paper §3.3 and appendix "Details of Depth-Aware
Matching"): ``phi_t = enc(I_t) + w * norm(enc(D_t))`` at the coarse (1/8) and fine (1/2)
levels, with the *frozen* LoFTR backbone ``enc`` applied to a normalised depth map.

The paper states that the depth input is normalised "to maintain a consistent scale" and
that the depth features are normalised so that they "serve as an auxiliary signal" --
without it "depth information overwhelms the matching process". It does not give the
formulas; these are ours:

Depth input (:func:`normalize_depth_input`)
  Per image, over the valid pixels (``depth > 0``, finite, inside the object mask when one
  is given), a robust min/max -- the ``p``-th and ``(100 - p)``-th percentiles ``lo``/``hi``
  -- maps depth to ``(hi - d) / (hi - lo)`` clipped to ``[0, 1]``: near = 1, far = 0, and
  invalid/background pixels = 0 (they continue the far end, as a background behind the
  object would). Why: (i) the backbone was trained on grayscale images in ``[0, 1]``, so the
  depth "image" lives in the same range; (ii) the query and the reference show the object
  at different distances, and only the *relative* shape is comparable -- a per-image affine
  normalisation removes distance (offset) and object depth extent (scale); (iii)
  percentiles instead of the raw extremes make it insensitive to the flying pixels that
  predicted depth has at silhouettes. A flat object (``hi - lo`` ~ 0) maps to 1.

Depth features (:func:`normalize_depth_features`)
  Per image and channel, over the valid cells of that level: instance normalisation of the
  depth features (zero mean, unit variance), rescaled channel-wise to the standard deviation
  of the RGB features of the same image, channel and cells, then multiplied by the fusion
  weight ``w`` (``LoFTRConfig.depth_weight``). Why: the backbone's response to a depth map
  has nothing to do with the response to the image in scale or offset; matched to the RGB
  features' per-channel spread, ``w`` directly sets the depth share (``w = 0.5``: a quarter of
  the RGB feature variance), so depth complements the appearance instead of dominating it,
  and the zero mean keeps the RGB features' per-channel offsets (which the frozen
  transformer was trained on) unchanged. Constant channels and empty masks give 0, never NaN.

Fusion modes (``LoFTRConfig.depth_fusion``)
  ``'add'`` (the paper's choice, default): the fused features replace the backbone features
  at both levels (coarse before the sinusoidal position encoding, fine before window
  extraction). ``'pe'`` (the paper's ablation): the normalised depth features are instead
  used as a positional-encoding signal -- added to the query and key inputs (not the values)
  of every coarse and fine transformer layer. ``'none'``: plain RGB LoFTR.
  With ``w = 0`` both modes reproduce the plain path exactly (``x + 0 * finite = x``).
"""

from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp

__all__ = ["depth_valid", "normalize_depth_input", "normalize_depth_features"]


def depth_valid(depth: jax.Array, mask: Optional[jax.Array] = None) -> jax.Array:
    """``[B, H, W]`` bool: finite, positive depth (and inside ``mask`` when given)."""
    valid = jnp.isfinite(depth) & (depth > 0)
    if mask is not None:
        valid = valid & mask.astype(bool)
    return valid


def normalize_depth_input(depth: jax.Array, valid: jax.Array, percentile: float = 1.0) -> jax.Array:
    """Normalise metric depth ``[B, H, W]`` (metres) to a ``[0, 1]`` "grayscale image"
    ``[B, H, W]``: ``(hi - d) / (hi - lo)`` clipped, ``lo``/``hi`` the ``percentile``-th and
    ``(100 - percentile)``-th percentiles of ``d`` over ``valid`` (per image); 0 where not
    valid; 1 on valid pixels of an image whose depth range is below 1e-6 m."""
    B = depth.shape[0]
    d = jnp.where(valid, depth, jnp.inf).reshape(B, -1)
    srt = jnp.sort(d, axis=1)
    n = jnp.sum(valid.reshape(B, -1), axis=1)
    last = jnp.maximum(n - 1, 0).astype(jnp.float32)
    q = float(percentile) / 100.0
    lo_i = jnp.clip(jnp.round(q * last), 0, last).astype(jnp.int32)
    hi_i = jnp.clip(jnp.round((1.0 - q) * last), 0, last).astype(jnp.int32)
    lo = jnp.take_along_axis(srt, lo_i[:, None], axis=1)[:, 0]
    hi = jnp.take_along_axis(srt, hi_i[:, None], axis=1)[:, 0]
    has = n > 0
    lo = jnp.where(has, lo, 0.0)[:, None, None]
    hi = jnp.where(has, hi, 0.0)[:, None, None]
    rng = hi - lo
    wide = rng > 1e-6
    safe = jnp.where(wide, rng, 1.0)
    dn = jnp.where(wide, jnp.clip((hi - jnp.where(valid, depth, 0.0)) / safe, 0.0, 1.0), 1.0)
    return jnp.where(valid, dn, 0.0).astype(jnp.float32)


def normalize_depth_features(feat_depth: jax.Array, feat_rgb: jax.Array,
                             valid: Optional[jax.Array] = None, eps: float = 1e-6) -> jax.Array:
    """``norm(enc(D))`` of one level.

    Args:
      feat_depth: ``[B, h, w, C]`` backbone features of the normalised depth map.
      feat_rgb: ``[B, h, w, C]`` backbone features of the image (sets the target spread).
      valid: optional ``[B, h, w]`` bool cells over which the statistics are taken (all
        cells when ``None``).
    Returns:
      ``[B, h, w, C]``: ``(f_D - mean_D) / sqrt(var_D + eps) * std_RGB`` per image and
      channel, statistics over the valid cells; 0 for an image without valid cells.
    """
    if valid is None:
        wgt = jnp.ones(feat_depth.shape[:3] + (1,), jnp.float32)
    else:
        wgt = valid.astype(jnp.float32)[..., None]
    n = jnp.maximum(jnp.sum(wgt, axis=(1, 2), keepdims=True), 1.0)
    mu_d = jnp.sum(feat_depth * wgt, axis=(1, 2), keepdims=True) / n
    var_d = jnp.sum(jnp.square(feat_depth - mu_d) * wgt, axis=(1, 2), keepdims=True) / n
    mu_i = jnp.sum(feat_rgb * wgt, axis=(1, 2), keepdims=True) / n
    var_i = jnp.sum(jnp.square(feat_rgb - mu_i) * wgt, axis=(1, 2), keepdims=True) / n
    return (feat_depth - mu_d) * jax.lax.rsqrt(var_d + eps) * jnp.sqrt(var_i)
