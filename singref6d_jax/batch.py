"""The batch dict of :func:`singref6d_jax.infer` / :func:`singref6d_jax.encode_reference`:
host-side validation (shapes, dtypes, intrinsics, rigid ``T_ref``, PRNG keys) with errors that
name the key, what it got and what was expected."""

from __future__ import annotations

from typing import Mapping

import jax
import numpy as np

from singref6d_jax.geometry import check_intrinsics, check_rigid_pose

__all__ = ["validate_batch", "require", "check_key", "check_pair_keys", "program_key"]


def require(batch, key, where="batch"):
    """``batch[key]``; a missing (or ``None``) entry is a ``ValueError`` naming it."""
    if key not in batch or batch[key] is None:
        raise ValueError(f"{where}: missing key {key!r}, expected it in the batch dict")
    return batch[key]


def validate_batch(batch: Mapping, cfg, *, with_query: bool = True,
                   with_ref: bool = True) -> dict:
    """Check shapes/dtypes of a batch dict (host side) and return it as NumPy arrays
    (``cfg``: the :class:`~singref6d_jax.pipeline.PipelineConfig`; its depth source says
    whether depth is required).

    Required: ``query_rgb``/``ref_rgb`` uint8 ``[B, H, W, 3]`` (the two sizes may differ),
    ``query_mask``/``ref_mask`` bool ``[B, H, W]``, ``K_query``/``K_ref`` ``[B, 3, 3]``,
    ``T_ref`` ``[B, 4, 4]``. Optional: ``query_depth``/``ref_depth`` float ``[B, H, W]`` metres
    (required for ``depth="oracle"``; non-finite values are treated as invalid = 0),
    ``key``: one PRNG key for the batch, ``jax.random.key(seed)`` or
    ``jax.random.PRNGKey(seed)`` (uint32 ``[2]``), not a bare int seed and not one key per
    pair (``None``: ``PRNGKey(0)``); or ``pair_keys``: one key per pair (typed ``[B]`` or raw
    uint32 ``[B, 2]``), so that a pair's RANSAC draws do not depend on the batch it runs in
    (not with ``key``). Raises ``ValueError`` naming the key, what it got and what was
    expected.
    """
    out: dict = {}
    sides = ([("query", "K_query")] if with_query else []) + ([("ref", "K_ref")] if with_ref else [])
    B = None
    for side, kname in sides:
        rgb = np.asarray(require(batch, f"{side}_rgb"))
        if rgb.ndim != 4 or rgb.shape[-1] != 3:
            raise ValueError(f"{side}_rgb: got shape {rgb.shape}, expected [B, H, W, 3]")
        if rgb.dtype != np.uint8:
            raise ValueError(f"{side}_rgb: got dtype {rgb.dtype}, expected uint8")
        b, H, W, _ = rgb.shape
        if b == 0 or H < 8 or W < 8:
            raise ValueError(f"{side}_rgb: got shape {rgb.shape}, expected a non-empty batch of "
                             "images at least 8x8")
        if B is None:
            B = b
        elif b != B:
            raise ValueError(f"{side}_rgb: got batch {b}, expected {B} (inconsistent batch sizes)")
        mask = np.asarray(require(batch, f"{side}_mask"))
        if mask.shape != (B, H, W):
            raise ValueError(f"{side}_mask: got shape {mask.shape}, expected {(B, H, W)}")
        if mask.dtype != bool:
            if not np.issubdtype(mask.dtype, np.integer):
                raise ValueError(f"{side}_mask: got dtype {mask.dtype}, expected bool")
            mask = mask != 0
        K = np.asarray(require(batch, kname))
        if K.shape != (B, 3, 3):
            raise ValueError(f"{kname}: got shape {K.shape}, expected {(B, 3, 3)}")
        K = check_intrinsics(K, kname)
        out[f"{side}_rgb"], out[f"{side}_mask"], out[kname] = rgb, mask, K
        d = batch.get(f"{side}_depth")
        if d is not None:
            d = np.asarray(d)
            if d.shape != (B, H, W):
                raise ValueError(f"{side}_depth: got shape {d.shape}, expected {(B, H, W)}")
            if not np.issubdtype(d.dtype, np.floating):
                raise ValueError(f"{side}_depth: got dtype {d.dtype}, expected float metres")
            d = np.where(np.isfinite(d) & (d > 0), d, 0.0).astype(np.float32)
            out[f"{side}_depth"] = d
        elif cfg.depth == "oracle":
            raise ValueError(f"{side}_depth: missing, expected [B, H, W] metres for depth='oracle'")
    if with_ref:
        T = np.asarray(require(batch, "T_ref"))
        if T.shape != (B, 4, 4):
            raise ValueError(f"T_ref: got shape {T.shape}, expected {(B, 4, 4)}")
        out["T_ref"] = check_rigid_pose(T, "T_ref")
    out["key"] = check_key(batch.get("key"))
    out["pair_keys"] = check_pair_keys(batch.get("pair_keys"), B)
    if out["pair_keys"] is not None and out["key"] is not None:
        raise ValueError("batch['pair_keys']: got it with batch['key'], expected one of the "
                         "two (pair_keys gives each pair its own key)")
    return out


def check_pair_keys(k, B: int):
    """``batch['pair_keys']``: ``None`` or one PRNG key per pair, typed (``[B]``) or raw
    (uint32 ``[B, 2]`` for threefry), so that a pair's RANSAC draws do not depend on the
    batch it runs in. Returned as a raw key array of the default implementation where it is
    one (as :func:`program_key`)."""
    if k is None:
        return None
    raw_shape = tuple(jax.random.key_data(jax.random.key(0)).shape)
    want = (f"one PRNG key per pair: typed keys of shape ({B},) or raw keys uint32 "
            f"{[B, *raw_shape]}")
    dt = getattr(k, "dtype", None)
    if dt is not None and jax.dtypes.issubdtype(dt, jax.dtypes.prng_key):
        if tuple(k.shape) != (B,):
            raise ValueError(f"batch['pair_keys']: got typed keys of shape {tuple(k.shape)}, "
                             f"expected {want}")
        if jax.random.key_impl(k) == jax.random.key_impl(jax.random.key(0)):
            return np.asarray(jax.random.key_data(k))
        return k
    shape = tuple(getattr(k, "shape", ()))
    if dt != np.uint32 or shape != (B,) + raw_shape:
        raise ValueError(f"batch['pair_keys']: got {type(k).__name__} of shape {shape} and "
                         f"dtype {dt}, expected {want}")
    return np.asarray(k)


def check_key(k):
    """``batch['key']``: ``None`` (the default key is used) or ONE PRNG key, a typed key
    (``jax.random.key(seed)``, shape ``()``) or a legacy raw key (``jax.random.PRNGKey(seed)``,
    uint32 of the default implementation's key shape, ``[2]`` for threefry). The pipeline
    splits it into one key per pair, so a batch of keys is rejected too. Returned as given."""
    if k is None:
        return None
    raw_shape = tuple(jax.random.key_data(jax.random.key(0)).shape)
    want = (f"one PRNG key for the whole batch: jax.random.key(seed) (a typed key, shape ()) "
            f"or jax.random.PRNGKey(seed) (uint32 {list(raw_shape)}); it is split into one "
            "key per pair")
    dt = getattr(k, "dtype", None)
    if dt is not None and jax.dtypes.issubdtype(dt, jax.dtypes.prng_key):
        if tuple(k.shape) != ():
            raise ValueError(f"batch['key']: got a typed key array of shape {tuple(k.shape)}, "
                             f"expected {want}")
        return k
    if dt is None or not hasattr(k, "shape"):
        raise ValueError(f"batch['key']: got {type(k).__name__} {k!r}, expected {want}")
    shape = tuple(k.shape)
    if dt == np.uint32 and shape == raw_shape:
        return k
    if dt == np.uint32 and len(shape) > len(raw_shape) and shape[-len(raw_shape):] == raw_shape:
        raise ValueError(f"batch['key']: got a batch of raw keys (uint32 {list(shape)}), "
                         f"expected {want}")
    raise ValueError(f"batch['key']: got an array of shape {shape} and dtype {dt}, "
                     f"expected {want}")


def program_key(k):
    """The key the jitted stages get: a raw key of the default implementation, so that
    ``None``, ``PRNGKey(seed)`` and ``key(seed)`` (same bits) run one compiled program; a
    typed key of another implementation is passed as it is."""
    if k is None:
        return jax.random.PRNGKey(0)
    if jax.dtypes.issubdtype(k.dtype, jax.dtypes.prng_key) and \
            jax.random.key_impl(k) == jax.random.key_impl(jax.random.key(0)):
        return jax.random.key_data(k)
    return k
