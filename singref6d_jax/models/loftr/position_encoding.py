"""LoFTR's 2-D sinusoidal positional encoding of the 1/8 coarse feature map.

The encoding is a constant of the feature-map size: channel ``4k`` holds ``sin(x f_k)``,
``4k+1`` ``cos(x f_k)``, ``4k+2`` ``sin(y f_k)`` and ``4k+3`` ``cos(y f_k)``, with 1-based
cell positions ``x = 1..w`` (columns) and ``y = 1..h`` (rows) and frequencies
``f_k = exp(2k * a)`` for ``k = 0 .. d/4 - 1``.

``temp_bug_fix`` picks the exponent ``a``:

* ``True`` (the corrected formula): ``a = -ln(10000) / (d / 2)``;
* ``False`` (the historical one, needed by the released ``outdoor_ds`` and ``indoor_ds``
  weights): the original code evaluated ``-ln(10000) / d // 2``, i.e. floor division of a
  small negative number, which is ``-1`` for every ``d > 4``, so ``f_k = exp(-2k)``.

Only ``indoor_ds_new`` was trained with ``temp_bug_fix=True``. The setting is not stored in
the checkpoints; the converter records it in the config sidecar.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

__all__ = ["frequency_exponent", "frequencies", "sine_position_encoding", "sine_position_encoding_jnp"]


def frequency_exponent(d_model: int, temp_bug_fix: bool) -> float:
    """The exponent ``a`` of ``f_k = exp(2k a)``."""
    if d_model % 4 != 0 or d_model <= 4:
        raise ValueError(f"d_model: got {d_model}, expected a multiple of 4 greater than 4")
    if temp_bug_fix:
        return -math.log(10000.0) / (d_model // 2)
    # Python evaluates ``a / b // 2`` as ``(a / b) // 2``: floor of a small negative -> -1.
    return float(math.floor((-math.log(10000.0) / d_model) / 2))


def frequencies(d_model: int, temp_bug_fix: bool) -> np.ndarray:
    """The ``d_model // 4`` angular frequencies (radians per cell), float32."""
    exponent = frequency_exponent(d_model, temp_bug_fix)
    steps = np.arange(0, d_model // 2, 2, dtype=np.float32)
    return np.exp(steps * np.float32(exponent)).astype(np.float32)


@lru_cache(maxsize=64)
def _encoding(d_model: int, h: int, w: int, temp_bug_fix: bool) -> np.ndarray:
    f = frequencies(d_model, temp_bug_fix)                     # [d/4]
    x = np.arange(1, w + 1, dtype=np.float32)[None, :, None]   # [1, w, 1] 1-based columns
    y = np.arange(1, h + 1, dtype=np.float32)[:, None, None]   # [h, 1, 1] 1-based rows
    pe = np.zeros((h, w, d_model), np.float32)
    pe[..., 0::4] = np.sin(x * f)
    pe[..., 1::4] = np.cos(x * f)
    pe[..., 2::4] = np.sin(y * f)
    pe[..., 3::4] = np.cos(y * f)
    pe.setflags(write=False)
    return pe


def sine_position_encoding(d_model: int, h: int, w: int, temp_bug_fix: bool) -> np.ndarray:
    """Positional encoding of an ``h x w`` coarse map.

    Returns a read-only float32 NumPy array ``[h, w, d_model]`` (channels last, rows ``y``,
    columns ``x``) to be added to the backbone's coarse features before the transformer.
    """
    if h < 1 or w < 1:
        raise ValueError(f"h, w: got {h}, {w}, expected positive sizes")
    return _encoding(int(d_model), int(h), int(w), bool(temp_bug_fix))


def sine_position_encoding_jnp(d_model: int, h: int, w: int, exponent):
    """Traceable variant: ``exponent`` (see :func:`frequency_exponent`) may be a traced
    scalar, so both variants share one compiled program. Returns ``[h, w, d_model]`` float32."""
    import jax.numpy as jnp
    steps = jnp.arange(0, d_model // 2, 2, dtype=jnp.float32)
    f = jnp.exp(steps * jnp.asarray(exponent, jnp.float32))            # [d/4]
    x = jnp.arange(1, w + 1, dtype=jnp.float32)[None, :, None] * f      # [1, w, d/4]
    y = jnp.arange(1, h + 1, dtype=jnp.float32)[:, None, None] * f      # [h, 1, d/4]
    sx = jnp.broadcast_to(jnp.sin(x), (h, w, d_model // 4))
    cx = jnp.broadcast_to(jnp.cos(x), (h, w, d_model // 4))
    sy = jnp.broadcast_to(jnp.sin(y), (h, w, d_model // 4))
    cy = jnp.broadcast_to(jnp.cos(y), (h, w, d_model // 4))
    return jnp.stack([sx, cx, sy, cy], axis=-1).reshape(h, w, d_model)
