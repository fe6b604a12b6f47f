"""DINOv2 ViT encoder (the Depth-Anything-V2 backbone) in Flax Linen.

Matches ``depth_anything_v2.dinov2.DinoVisionTransformer`` as built by the official
``DINOv2(model_name)`` (patch 14, pretraining grid 37x37 = 518 px, LayerScale, no register
tokens, no antialias) and, with ``pos_interp="size"``, Hugging Face's ``Dinov2Backbone``.

Layout: images NHWC ``[B, H, W, 3]`` (ImageNet-normalised RGB, ``H`` and ``W`` multiples of
the patch size); tokens ``[B, 1 + h*w, D]`` with the class token first and the patch tokens
in row-major ``(row, col)`` order of the ``h x w = H/14 x W/14`` patch grid.

Parameter tree (names follow the PyTorch module names; ``blocks.3`` -> ``blocks_3``)::

    cls_token [1, 1, D]   pos_embed [1, 1 + g*g, D]   mask_token [1, D] (unused at inference)
    patch_embed/proj/{kernel [14, 14, 3, D], bias [D]}
    blocks_i/{norm1, norm2}/{scale, bias} [D]
    blocks_i/attn/qkv/{kernel [D, 3D], bias}   blocks_i/attn/proj/{kernel [D, D], bias}
    blocks_i/ls1/gamma [D]   blocks_i/ls2/gamma [D]
    blocks_i/mlp/{fc1 [D, 4D], fc2 [4D, D]}      (ffn="mlp": vits/vitb/vitl)
    blocks_i/mlp/{w12 [D, 2F], w3 [F, D]}        (ffn="swiglu": vitg, F = 4096)
    norm/{scale, bias} [D]

Numerics that matter for parity (see ``../shared/DESIGN.md`` §5): LayerNorm eps 1e-6,
exact (erf) GELU, ``q`` scaled by ``head_dim ** -0.5`` before ``q @ k^T``, and the
position-embedding interpolation -- bicubic with PyTorch's kernel (``A = -0.75``, clamped
borders, no antialias) and, for the official code,
``scale_factor = ((h + 0.1) / g, (w + 0.1) / g)`` with PyTorch's scale-factor coordinate
map; skipped only for a square ``g x g`` grid.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from .. import precision
from .resample import resize_bicubic_torch

__all__ = ["DinoV2Config", "DinoV2", "interpolate_pos_embed", "swiglu_hidden", "DTYPES",
           "fused_attention"]

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


def swiglu_hidden(embed_dim: int, mlp_ratio: float) -> int:
    """Hidden width of DINOv2's fused SwiGLU FFN (vitg: 1536 -> 4096)."""
    hidden = int(embed_dim * mlp_ratio)
    return (int(hidden * 2 / 3) + 7) // 8 * 8


@dataclass(frozen=True)
class DinoV2Config:
    """DINOv2 encoder hyper-parameters.

    Attributes:
      embed_dim: token width ``D`` (vits 384, vitb 768, vitl 1024, vitg 1536).
      depth: number of transformer blocks.
      num_heads: attention heads (``D`` must be divisible by it).
      mlp_ratio: FFN hidden width / ``D``.
      ffn: ``"mlp"`` (fc1-GELU-fc2) or ``"swiglu"`` (vitg's fused SwiGLU).
      patch_size: patch side in pixels (14).
      pos_grid: side ``g`` of the pretraining position-embedding grid (37 = 518 / 14).
      pos_interp: ``"offset"`` (official DINOv2: scale factor ``(n + offset) / g``) or
        ``"size"`` (Hugging Face: resize to ``n`` by size).
      interpolate_offset: the official ``+0.1`` (used with ``pos_interp="offset"``).
      layer_norm_eps: LayerNorm epsilon (1e-6).
      dtype: compute dtype name, ``"float32"`` or ``"bfloat16"``: the inputs of every matmul
        (float32 accumulation and results; params, LayerNorms, softmax and activations stay
        float32 -- see :mod:`singref6d_jax.precision`).
      attn_q_chunk: attention is computed one image and at most this many query rows at a
        time, in balanced chunks (a speed knob, numerically equivalent; ``0`` = the whole
        batch at once). 512 = 3 steps of 457 rows per image at 518x518, the fastest we
        measured on a 2-core CPU (see benchmarks/RESULTS.md). On GPUs the attention is one
        fused ``jax.nn.dot_product_attention`` call instead (:func:`fused_attention`).
    """

    embed_dim: int = 384
    depth: int = 12
    num_heads: int = 6
    mlp_ratio: float = 4.0
    ffn: str = "mlp"
    patch_size: int = 14
    pos_grid: int = 37
    pos_interp: str = "offset"
    interpolate_offset: float = 0.1
    layer_norm_eps: float = 1e-6
    dtype: str = "float32"
    attn_q_chunk: int = 512

    def __post_init__(self):
        for name in ("embed_dim", "depth", "num_heads", "patch_size", "pos_grid"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"DinoV2Config.{name}: got {v!r}, expected a positive int")
        if self.embed_dim % self.num_heads:
            raise ValueError(f"DinoV2Config.num_heads: got {self.num_heads}, expected a divisor "
                             f"of embed_dim={self.embed_dim}")
        if self.ffn not in ("mlp", "swiglu"):
            raise ValueError(f"DinoV2Config.ffn: got {self.ffn!r}, expected 'mlp' or 'swiglu'")
        if self.pos_interp not in ("offset", "size"):
            raise ValueError(f"DinoV2Config.pos_interp: got {self.pos_interp!r}, "
                             "expected 'offset' (official) or 'size' (Hugging Face)")
        if self.dtype not in DTYPES:
            raise ValueError(f"DinoV2Config.dtype: got {self.dtype!r}, expected one of {sorted(DTYPES)}")

    def replace(self, **kw) -> "DinoV2Config":
        return dataclasses.replace(self, **kw)


def interpolate_pos_embed(pos_embed: jnp.ndarray, grid_hw: tuple[int, int],
                          cfg: DinoV2Config) -> jnp.ndarray:
    """Position embeddings for an ``h x w`` patch grid.

    Args:
      pos_embed: ``[1, 1 + g*g, D]`` learnt embeddings (class token first, then the ``g x g``
        grid row-major).
      grid_hw: ``(h, w)`` patch grid of the input.
      cfg: supplies ``pos_grid``, ``pos_interp`` and ``interpolate_offset``.

    Returns: ``[1, 1 + h*w, D]`` (float32 like ``pos_embed``).
    """
    h, w = int(grid_hw[0]), int(grid_hw[1])
    g = cfg.pos_grid
    n = pos_embed.shape[1] - 1
    if n != g * g:
        raise ValueError(f"pos_embed: got {n} patch positions, expected pos_grid**2 = {g * g}")
    if h * w == n and h == w:  # the official (and HF) shortcut: square pretraining grid
        return pos_embed
    d = pos_embed.shape[-1]
    cls_pos = pos_embed[:, :1]
    grid = pos_embed[0, 1:].reshape(g, g, d).astype(jnp.float32)
    if cfg.pos_interp == "offset":
        sqrt_n = math.sqrt(n)
        sf = (float(h + cfg.interpolate_offset) / sqrt_n, float(w + cfg.interpolate_offset) / sqrt_n)
        out = resize_bicubic_torch(grid, scale_factor=sf)
    else:
        out = resize_bicubic_torch(grid, size=(h, w))
    if out.shape[:2] != (h, w):  # the official code asserts the same
        raise ValueError(f"pos_embed interpolation: got a {out.shape[:2]} grid, expected {(h, w)}")
    return jnp.concatenate([cls_pos, out.reshape(1, h * w, d).astype(pos_embed.dtype)], axis=1)


class _Dense(nn.Module):
    """Linear layer ``x @ kernel + bias``: float32 params, the product in the compute dtype
    with float32 accumulation (:func:`singref6d_jax.precision.dot`); float32 result."""

    features: int
    dtype: jnp.dtype = jnp.float32
    use_bias: bool = True

    @nn.compact
    def __call__(self, x):
        k = self.param("kernel", nn.initializers.lecun_normal(), (x.shape[-1], self.features))
        y = precision.dot(x, k, self.dtype)
        if self.use_bias:
            y = y + self.param("bias", nn.initializers.zeros, (self.features,))
        return y


class _LayerScale(nn.Module):
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        g = self.param("gamma", nn.initializers.ones, (x.shape[-1],))
        return x * g


# attention steps (images x query chunks) up to which the chunk loop is unrolled: covers
# batch 8 at 518x518 (24 steps; 4.6% faster than the loop, compile 6.1 s instead of 2.7 s)
_MAX_UNROLLED = 32


def _attend(q, k, v, dtype):
    """softmax(q k^T) v for one query chunk: ``q [B, H, c, hd]``, ``k, v [B, H, N, hd]``.

    The normalisation is applied after the ``p @ v`` product (``c x hd`` divisions instead
    of ``c x N``); both products take ``dtype`` inputs and accumulate in float32; logits,
    max, exp, sum and the float32 result stay float32."""
    logits = precision.einsum("bhqd,bhkd->bhqk", q, k, dtype=dtype)
    m = jax.lax.stop_gradient(jnp.max(logits, axis=-1, keepdims=True))
    e = jnp.exp(logits - m)
    s = jnp.sum(e, axis=-1, keepdims=True)
    o = precision.einsum("bhqk,bhkd->bhqd", e, v, dtype=dtype)
    return o / s


def fused_attention() -> bool:
    """Whether the ViT attention runs as one ``jax.nn.dot_product_attention`` call (on GPUs:
    cuDNN's fused kernel for bf16, XLA's otherwise) instead of the query-chunked CPU path
    below. Decided at trace time from the default backend."""
    return jax.default_backend() in ("gpu", "cuda", "rocm")


class _Attention(nn.Module):
    num_heads: int
    dtype: jnp.dtype = jnp.float32
    q_chunk: int = 512

    @nn.compact
    def __call__(self, x):
        b, n, d = x.shape
        hd = d // self.num_heads
        qkv = _Dense(3 * d, self.dtype, name="qkv")(x)
        # heads-major [3, B, H, N, hd]: one explicit transpose makes both attention matmuls
        # plain batched GEMMs (~25% faster on XLA:CPU than contracting in [B, N, H, hd])
        qkv = qkv.reshape(b, n, 3, self.num_heads, hd).transpose(2, 0, 3, 1, 4)
        # q scaled in float32 (as the reference), then q, k, v cast once to the compute dtype
        q = (qkv[0] * jnp.float32(hd ** -0.5)).astype(self.dtype)
        k, v = qkv[1].astype(self.dtype), qkv[2].astype(self.dtype)
        c = self.q_chunk
        if fused_attention():
            # [B, N, H, hd] layout; q is already scaled (scale=1); float32 softmax inside
            o = jax.nn.dot_product_attention(q.transpose(0, 2, 1, 3), k.transpose(0, 2, 1, 3),
                                             v.transpose(0, 2, 1, 3), scale=1.0)
            o = o.astype(jnp.float32).reshape(b, n, d)
        elif c <= 0:
            o = _attend(q, k, v, self.dtype).transpose(0, 2, 1, 3).reshape(b, n, d)
        else:
            # One image and one chunk of at most ``c`` query rows at a time (balanced
            # chunks): each step's [H, c, N] logits go through max / exp / sum / p@v while
            # they are still in cache, instead of streaming N x N matrices through memory
            # three times, and the step size does not grow with the batch (with all images
            # in each step, batch 8 ran 15% slower per image than batch 1).
            nc = -(-n // c)
            c = -(-n // nc)          # balanced: the last chunk is at most nc - 1 rows shorter
            if b * nc <= _MAX_UNROLLED:
                # few steps: static slices, unrolled -- XLA:CPU may run the independent steps
                # concurrently (3-5% faster than the loop below at 518x518, batch 1-8)
                rows = [jnp.concatenate([_attend(q[i:i + 1, :, j:j + c], k[i:i + 1], v[i:i + 1],
                                                 self.dtype) for j in range(0, n, c)], axis=2)
                        for i in range(b)]
                o = jnp.concatenate(rows, axis=0).transpose(0, 2, 1, 3).reshape(b, n, d)
            else:
                # many steps (large batches): a sequential loop keeps the program small
                qp = jnp.pad(q, ((0, 0), (0, 0), (0, nc * c - n), (0, 0)))
                qp = qp.reshape(b, self.num_heads, nc, c, hd).transpose(0, 2, 1, 3, 4)
                qp = qp.reshape(b * nc, self.num_heads, c, hd)
                idx = jnp.repeat(jnp.arange(b), nc)

                def step(args):
                    qq, i = args
                    kk = jax.lax.dynamic_index_in_dim(k, i, 0, keepdims=True)
                    vv = jax.lax.dynamic_index_in_dim(v, i, 0, keepdims=True)
                    return _attend(qq[None], kk, vv, self.dtype)[0]

                o = jax.lax.map(step, (qp, idx))                  # [b * nc, H, c, hd]
                o = o.reshape(b, nc, self.num_heads, c, hd).transpose(0, 1, 3, 2, 4)
                o = o.reshape(b, nc * c, d)[:, :n]
        return _Dense(d, self.dtype, name="proj")(o)


class _Mlp(nn.Module):
    hidden: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        d = x.shape[-1]
        h = _Dense(self.hidden, self.dtype, name="fc1")(x)
        h = jax.nn.gelu(h, approximate=False)
        return _Dense(d, self.dtype, name="fc2")(h)


class _SwiGLU(nn.Module):
    hidden: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        d = x.shape[-1]
        x12 = _Dense(2 * self.hidden, self.dtype, name="w12")(x)
        x1, x2 = x12[..., : self.hidden], x12[..., self.hidden:]
        return _Dense(d, self.dtype, name="w3")(jax.nn.silu(x1) * x2)


class _Block(nn.Module):
    cfg: DinoV2Config

    @nn.compact
    def __call__(self, x):
        cfg = self.cfg
        dt = DTYPES[cfg.dtype]
        ln = lambda name: nn.LayerNorm(epsilon=cfg.layer_norm_eps, dtype=jnp.float32,  # noqa: E731
                                       name=name)
        attn = _Attention(cfg.num_heads, dt, cfg.attn_q_chunk, name="attn")
        x = x + _LayerScale(dt, name="ls1")(attn(ln("norm1")(x)))
        if cfg.ffn == "mlp":
            ffn = _Mlp(int(cfg.embed_dim * cfg.mlp_ratio), dt, name="mlp")
        else:
            ffn = _SwiGLU(swiglu_hidden(cfg.embed_dim, cfg.mlp_ratio), dt, name="mlp")
        return x + _LayerScale(dt, name="ls2")(ffn(ln("norm2")(x)))


class DinoV2(nn.Module):
    """DINOv2 ViT returning normalised intermediate layers.

    ``__call__(x, layers)``:
      x: ``[B, H, W, 3]`` normalised image, ``H, W`` multiples of ``cfg.patch_size``.
      layers: indices of the blocks whose outputs to return (0-based, e.g. ``(2, 5, 8, 11)``).
    Returns: a list, one entry per requested layer, of ``(patch_tokens [B, h*w, D],
    class_token [B, D])``, each taken through the final LayerNorm (``norm``); ``h = H/14``,
    ``w = W/14``.
    """

    cfg: DinoV2Config

    @nn.compact
    def __call__(self, x, layers: Sequence[int]):
        cfg = self.cfg
        dt = DTYPES[cfg.dtype]
        p = cfg.patch_size
        d = cfg.embed_dim
        if x.ndim != 4 or x.shape[-1] != 3:
            raise ValueError(f"x: got shape {x.shape}, expected [B, H, W, 3]")
        b, hh, ww, _ = x.shape
        if hh % p or ww % p or hh == 0 or ww == 0:
            raise ValueError(f"x: got spatial size {hh}x{ww}, expected positive multiples of {p}")
        layers = tuple(int(i) for i in layers)
        if not layers or min(layers) < 0 or max(layers) >= cfg.depth:
            raise ValueError(f"layers: got {layers}, expected indices in [0, {cfg.depth})")
        h, w = hh // p, ww // p

        cls_token = self.param("cls_token", nn.initializers.normal(1e-6), (1, 1, d))
        pos_embed = self.param("pos_embed", nn.initializers.normal(0.02), (1, cfg.pos_grid ** 2 + 1, d))
        self.param("mask_token", nn.initializers.zeros, (1, d))  # kept for exact checkpoints

        # Patch embedding: a 14x14 stride-14 conv == a matmul over unfolded patches.
        pe = _PatchEmbed(d, p, dt, name="patch_embed")(x)  # [B, h*w, D]

        # The residual stream, LayerNorms and activations stay float32 (also with
        # dtype=bfloat16: only the inputs of the matmuls are cast to the compute dtype).
        pos = interpolate_pos_embed(pos_embed, (h, w), cfg)
        tok = jnp.concatenate([jnp.broadcast_to(cls_token, (b, 1, d)), pe.astype(jnp.float32)], axis=1)
        tok = tok + pos

        norm = nn.LayerNorm(epsilon=cfg.layer_norm_eps, dtype=jnp.float32, name="norm")
        outs = []
        last = max(layers)
        for i in range(cfg.depth):
            blk = _Block(cfg, name=f"blocks_{i}")
            if i > last and not self.is_initializing():
                break  # later blocks do not influence the requested layers
            tok = blk(tok)
            if i in layers:
                y = norm(tok)
                outs.append((y[:, 1:], y[:, 0]))
        return outs


class _PatchProj(nn.Module):
    """The patch conv ``proj`` (kernel ``[p, p, 3, D]``) applied to unfolded patches."""

    features: int
    patch: int
    in_chans: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, patches):
        p, c = self.patch, self.in_chans
        k = self.param("kernel", nn.initializers.lecun_normal(), (p, p, c, self.features))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        y = precision.dot(patches, k.reshape(p * p * c, self.features), self.dtype)
        return y + bias


class _PatchEmbed(nn.Module):
    """``[B, H, W, C]`` -> ``[B, (H/p) * (W/p), D]``, patches row-major (PyTorch's
    ``proj(x).flatten(2).transpose(1, 2)``)."""

    embed_dim: int
    patch: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x):
        b, hh, ww, c = x.shape
        p = self.patch
        h, w = hh // p, ww // p
        patches = x.reshape(b, h, p, w, p, c).transpose(0, 1, 3, 2, 4, 5)
        patches = patches.reshape(b, h * w, p * p * c)
        return _PatchProj(self.embed_dim, p, c, self.dtype, name="proj")(patches)
