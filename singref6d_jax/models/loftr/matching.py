"""LoFTR's matching stages as plain ``jnp`` functions with static shapes (no Flax).

Coarse cells are indexed row-major: cell ``i`` of an ``h x w`` coarse map is row
``i // w``, column ``i % w`` and sits on pixel ``(u, v) = (8 * (i % w), 8 * (i // w))``
(the LoFTR reference frame, which kornia and the official code output; see
``loftr.py`` for the half-pixel remark).

* :func:`coarse_confidence`: dual-softmax confidence ``P = softmax_rows(S) * softmax_cols(S)``
  with ``S = <f0 / sqrt(C), f1 / sqrt(C)> / temperature``; masked pairs get ``S = -1e9``
  and ``P = 0``.
* :func:`select_coarse_matches`: row maximum, mutual nearest neighbour, threshold (strict
  ``P > max(threshold, 0)``), border removal, then the best ``K`` rows by confidence into
  fixed slots with ``lax.top_k`` (valid slots first, decreasing confidence).
* :func:`gather_windows`: the ``w x w`` fine windows (row-major offsets, zero padding
  ``w // 2``) centred on fine cell ``stride * (row, col)`` of each selected coarse cell;
  equal to PyTorch ``F.unfold(kernel=w, stride=4, padding=w // 2)`` indexed at the cell.
* :func:`fine_expectation`: softmax heatmap of the centre feature of window 0 against the
  window-1 features (temperature ``sqrt(C)``), its spatial expectation in ``[-1, 1]`` window
  coordinates ``(x, y)`` and the summed standard deviation ``sqrt(var_x) + sqrt(var_y)``.
* :func:`border_keep`: which cells survive border removal.
"""

from __future__ import annotations

import math
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["coarse_confidence", "similarity", "border_keep", "select_coarse_matches", "gather_windows",
           "fine_expectation", "cell_to_pixel", "MASKED_SIMILARITY"]

MASKED_SIMILARITY = -1e9


def coarse_confidence(feat0: jax.Array, feat1: jax.Array, temperature: float,
                      mask0: Optional[jax.Array] = None,
                      mask1: Optional[jax.Array] = None) -> jax.Array:
    """Dual-softmax confidence matrix.

    Args:
      feat0: ``[B, L, C]`` transformed coarse tokens of image 0.
      feat1: ``[B, S, C]`` of image 1.
      temperature: softmax temperature (0.1 in LoFTR; may be traced).
      mask0, mask1: optional ``[B, L]`` / ``[B, S]`` bool coarse-cell masks.
    Returns:
      ``[B, L, S]`` float32 confidence in ``[0, 1]``; 0 where either cell is masked.
    """
    c = feat0.shape[-1]
    scale = 1.0 / math.sqrt(c)
    sim = similarity(feat0 * scale, feat1 * scale) / temperature
    valid = None
    if mask0 is not None:
        valid = mask0.astype(bool)[:, :, None]
    if mask1 is not None:
        v1 = mask1.astype(bool)[:, None, :]
        valid = v1 if valid is None else (valid & v1)
    if valid is not None:
        sim = jnp.where(valid, sim, MASKED_SIMILARITY)
    conf = jax.nn.softmax(sim, axis=1) * jax.nn.softmax(sim, axis=2)
    if valid is not None:
        conf = jnp.where(valid, conf, 0.0)
    return conf


def similarity(a: jax.Array, b: jax.Array, chunk: int = 64) -> jax.Array:
    """``einsum('blc,bsc->bls', a, b)`` accumulated over channel chunks of ``chunk`` that are
    then summed pairwise. The similarities reach ~100-200 (before the 0.1 temperature) and the
    dual softmax turns their absolute rounding error into relative confidence error; XLA's CPU
    GEMM accumulates the 256 channels with about twice the error of MKL's, and chunking
    brings it below (same FLOPs, a few extra passes over the ``[L, S]`` matrix)."""
    c = a.shape[-1]
    edges = list(range(0, c, chunk)) + [c]
    parts = [jnp.einsum("blc,bsc->bls", a[..., lo:hi], b[..., lo:hi])
             for lo, hi in zip(edges[:-1], edges[1:])]
    while len(parts) > 1:
        parts = [parts[i] + parts[i + 1] if i + 1 < len(parts) else parts[i]
                 for i in range(0, len(parts), 2)]
    return parts[0]


def border_keep(h: int, w: int, border: int) -> np.ndarray:
    """``[h * w]`` bool (NumPy, static): cells at least ``border`` cells from every edge."""
    r = np.arange(h)[:, None]
    c = np.arange(w)[None, :]
    if border <= 0:
        keep = np.ones((h, w), bool)
    else:
        keep = (r >= border) & (c >= border) & (r < h - border) & (c < w - border)
    return keep.reshape(-1)


def select_coarse_matches(conf: jax.Array, hw0: tuple[int, int], hw1: tuple[int, int], *,
                          threshold: float, border_rm: int, num_slots: int):
    """Mutual-nearest-neighbour coarse matches in ``K = min(num_slots, L)`` static slots.

    Args:
      conf: ``[B, L, S]`` confidence matrix (``L = h0 * w0``, ``S = h1 * w1``).
      hw0, hw1: coarse map sizes ``(h, w)`` (static).
      threshold: keep ``conf > max(threshold, 0)`` (may be traced).
      border_rm: border width in cells removed on both maps.
      num_slots: slot capacity.
    Returns:
      ``(i_ids, j_ids, score, valid)``, each ``[B, K]``: cell indices in image 0 / image 1,
      the confidence and the validity; valid slots first by decreasing confidence. Invalid
      slots hold arbitrary in-range indices and score 0.
    """
    B, L, S = conf.shape
    if hw0[0] * hw0[1] != L or hw1[0] * hw1[1] != S:
        raise ValueError(f"conf: got shape {conf.shape}, expected [B, {hw0[0] * hw0[1]}, "
                         f"{hw1[0] * hw1[1]}] for coarse maps {hw0} and {hw1}")
    row_max = jnp.max(conf, axis=2)                              # [B, L]
    j_all = jnp.argmax(conf, axis=2).astype(jnp.int32)            # first maximum
    col_max = jnp.max(conf, axis=1)                              # [B, S]
    mutual = jnp.take_along_axis(col_max, j_all, axis=1) == row_max
    keep0 = jnp.asarray(border_keep(*hw0, border_rm))
    keep1 = jnp.asarray(border_keep(*hw1, border_rm))
    ok = (row_max > jnp.maximum(jnp.asarray(threshold, conf.dtype), 0.0)) & mutual & keep0[None, :] & keep1[j_all]
    k = min(int(num_slots), L)
    key = jnp.where(ok, row_max, -1.0)
    _, i_ids = jax.lax.top_k(key, k)
    i_ids = i_ids.astype(jnp.int32)
    valid = jnp.take_along_axis(ok, i_ids, axis=1)
    j_ids = jnp.take_along_axis(j_all, i_ids, axis=1)
    score = jnp.where(valid, jnp.take_along_axis(row_max, i_ids, axis=1), 0.0)
    return i_ids, j_ids, score, valid


def cell_to_pixel(ids: jax.Array, w: int, stride: int) -> jax.Array:
    """Cell indices ``[...]`` of a ``w``-wide map -> pixel ``(u, v) = stride * (col, row)``,
    ``[..., 2]`` float32."""
    return jnp.stack([ids % w, ids // w], axis=-1).astype(jnp.float32) * float(stride)


def gather_windows(feat: jax.Array, ids: jax.Array, w_coarse: int, window: int,
                   stride: int) -> jax.Array:
    """Fine windows around selected coarse cells.

    Args:
      feat: ``[B, Hf, Wf, C]`` fine feature map.
      ids: ``[B, K]`` coarse cell indices (row-major over a map ``w_coarse`` wide).
      w_coarse: width of the coarse map.
      window: window side ``w`` (5 in LoFTR).
      stride: fine cells per coarse cell (4).
    Returns:
      ``[B, K, w * w, C]``: window offsets row-major, zeros outside the map.
    """
    B, K = ids.shape
    pad = window // 2
    fp = jnp.pad(feat, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    off = jnp.arange(window, dtype=jnp.int32)
    rows = ((ids // w_coarse) * stride)[..., None] + off         # [B, K, w]
    cols = ((ids % w_coarse) * stride)[..., None] + off
    b = jnp.arange(B, dtype=jnp.int32)[:, None, None, None]
    win = fp[b, rows[:, :, :, None], cols[:, :, None, :]]          # [B, K, w, w, C]
    return win.reshape(B, K, window * window, feat.shape[-1])


def fine_expectation(feat0: jax.Array, feat1: jax.Array):
    """Sub-pixel refinement by spatial expectation.

    Args:
      feat0, feat1: ``[M, w*w, C]`` transformed fine windows.
    Returns:
      ``(coords [M, 2], std [M])``: the expected ``(x, y)`` position of the centre of window 0
      inside window 1 in normalised window coordinates ``[-1, 1]`` (corner-aligned), and
      ``sqrt(var_x) + sqrt(var_y)`` of the heatmap (variances floored at 1e-10).
    """
    M, WW, C = feat1.shape
    W = int(round(math.sqrt(WW)))
    centre = feat0[:, WW // 2, :]
    sim = jnp.einsum("mc,mrc->mr", centre, feat1) * (1.0 / C ** 0.5)
    heat = jax.nn.softmax(sim, axis=1)
    g = np.linspace(-1.0, 1.0, W, dtype=np.float32)
    gx = jnp.asarray(np.tile(g, W))          # x varies fastest (row-major window)
    gy = jnp.asarray(np.repeat(g, W))
    ex = jnp.sum(heat * gx, axis=1)
    ey = jnp.sum(heat * gy, axis=1)
    vx = jnp.sum(heat * gx * gx, axis=1) - ex * ex
    vy = jnp.sum(heat * gy * gy, axis=1) - ey * ey
    std = jnp.sqrt(jnp.maximum(vx, 1e-10)) + jnp.sqrt(jnp.maximum(vy, 1e-10))
    return jnp.stack([ex, ey], axis=-1), std
