"""``infer(params, batch)``: the whole SingRef6D pipeline, batched and jit-compiled.

Steps for each (query, reference) pair of a batch:

1. ROI crops around the object masks, resized to ``crop_size`` x ``crop_size`` with the
   intrinsics adjusted (:mod:`singref6d_jax.roi`);
2. metric depth of both crops — the learned SingRef6D depth model (frozen Depth-Anything-V2
   + token scalers + dynamic scale layer), optionally refined by a raw-depth prior, or the
   ``query_depth`` / ``ref_depth`` given in the batch ("oracle", the paper's GT-depth rows);
3. matching inside the crop masks — depth-aware LoFTR, or the SIFT baseline;
4. back-projection of the matches with the crop depth and crop intrinsics;
5. RANSAC (weighted Procrustes) -> ``T_q2r``; ``T_query = inv(T_q2r) @ T_ref``.

With ``matcher="loftr"`` the path runs as two compiled programs with no host round-trip
between them (arrays stay on the device): the reference encoding (crop -> depth -> 3-D
points -> LoFTR features; :func:`encode_reference`) and the query program (crop -> depth
-> features -> matching -> RANSAC -> pose), batched over pairs. Keeping the reference
encoding a program of its own is what makes a cached reference give bit-identical results.
SIFT runs on the host (OpenCV) between the jitted crop / depth stages and a jitted pose
stage.

A reference can be encoded once (:func:`encode_reference`) and reused for many queries:
its crop, depth, 3-D points and (for LoFTR) backbone features are cached.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np

from singref6d_jax.correspondence import pose_from_matches
from singref6d_jax.geometry import backproject_depth, check_intrinsics
from singref6d_jax.matching.padded import Matches
from singref6d_jax.matching.sift import SiftConfig, sift_match
from singref6d_jax.pose import RansacConfig
from singref6d_jax.roi import crop_view, uncrop_points

__all__ = ["PipelineConfig", "infer", "encode_reference", "validate_batch", "TRACE_COUNT"]

DEPTH_SOURCES = ("learned", "oracle")
MATCHERS = ("loftr", "sift")
TRACE_COUNT = {"core": 0, "pose": 0, "crop": 0}


@dataclass(frozen=True)
class PipelineConfig:
    """Static pipeline settings (hashable).

    depth: ``"learned"`` (needs ``params["depth"]``/``params["scaler"]`` and
      ``depth_model``) or ``"oracle"`` (uses ``query_depth``/``ref_depth`` of the batch).
    matcher: ``"loftr"`` (needs ``params["matcher"]`` and ``loftr``) or ``"sift"``.
    depth_prior: with ``depth="learned"``, refine the prediction with the raw depth in the
      batch (the paper's optional depth prior) when it is present.
    crop_size, crop_margin: ROI crop side (pixels) and margin (fraction of the box side).
    ransac: :class:`~singref6d_jax.pose.RansacConfig`.
    sift: :class:`~singref6d_jax.matching.sift.SiftConfig` for the SIFT matcher.
    depth_model: ``SingRefDepthConfig`` of the learned depth model.
    loftr: ``LoFTRConfig`` of the matcher.
    """
    depth: str = "learned"
    matcher: str = "loftr"
    depth_prior: bool = False
    crop_size: int = 256
    crop_margin: float = 0.1
    ransac: RansacConfig = field(default_factory=lambda: RansacConfig(inlier_threshold=0.01))
    sift: SiftConfig = field(default_factory=lambda: SiftConfig(num_slots=1024))
    depth_model: Any = None
    loftr: Any = None

    def __post_init__(self):
        if self.depth not in DEPTH_SOURCES:
            raise ValueError(f"depth: got {self.depth!r}, expected one of {DEPTH_SOURCES}")
        if self.matcher not in MATCHERS:
            raise ValueError(f"matcher: got {self.matcher!r}, expected one of {MATCHERS}")
        if self.crop_size < 16 or self.crop_size % 8:
            raise ValueError(f"crop_size: got {self.crop_size}, expected a multiple of 8 >= 16")
        if self.depth == "learned" and self.depth_model is None:
            raise ValueError("depth_model: got None, expected a SingRefDepthConfig for "
                             "depth='learned' (or use depth='oracle')")
        if self.matcher == "loftr" and self.loftr is None:
            raise ValueError("loftr: got None, expected a LoFTRConfig for matcher='loftr' "
                             "(or use matcher='sift')")

    def replace(self, **kw) -> "PipelineConfig":
        return dataclasses.replace(self, **kw)


# ----------------------------------------------------------------------------- validation

def _req(batch, key, where="batch"):
    if key not in batch or batch[key] is None:
        raise ValueError(f"{where}: missing key {key!r}, expected it in the batch dict")
    return batch[key]


def validate_batch(batch: Mapping, cfg: PipelineConfig, *, with_query: bool = True,
                   with_ref: bool = True) -> dict:
    """Check shapes/dtypes of a batch dict (host side) and return it as NumPy arrays.

    Required: ``query_rgb``/``ref_rgb`` uint8 ``[B, H, W, 3]`` (the two sizes may differ),
    ``query_mask``/``ref_mask`` bool ``[B, H, W]``, ``K_query``/``K_ref`` ``[B, 3, 3]``,
    ``T_ref`` ``[B, 4, 4]``. Optional: ``query_depth``/``ref_depth`` float ``[B, H, W]`` metres
    (required for ``depth="oracle"``; non-finite values are treated as invalid = 0),
    ``key`` (PRNG key). Raises ``ValueError`` naming the key, what it got and what was
    expected.
    """
    out: dict = {}
    sides = ([("query", "K_query")] if with_query else []) + ([("ref", "K_ref")] if with_ref else [])
    B = None
    for side, kname in sides:
        rgb = np.asarray(_req(batch, f"{side}_rgb"))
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
        mask = np.asarray(_req(batch, f"{side}_mask"))
        if mask.shape != (B, H, W):
            raise ValueError(f"{side}_mask: got shape {mask.shape}, expected {(B, H, W)}")
        if mask.dtype != bool:
            if not np.issubdtype(mask.dtype, np.integer):
                raise ValueError(f"{side}_mask: got dtype {mask.dtype}, expected bool")
            mask = mask != 0
        K = np.asarray(_req(batch, kname))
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
        T = np.asarray(_req(batch, "T_ref"))
        if T.shape != (B, 4, 4):
            raise ValueError(f"T_ref: got shape {T.shape}, expected {(B, 4, 4)}")
        if not np.all(np.isfinite(T)):
            raise ValueError("T_ref: got non-finite entries, expected finite object->camera poses")
        out["T_ref"] = T.astype(np.float32)
    out["key"] = batch.get("key")
    return out


# ----------------------------------------------------------------------------- stages

def _crop(rgb, mask, K, depth, cfg: PipelineConfig):
    hw = (cfg.crop_size, cfg.crop_size)
    f = lambda r, m, k, d: crop_view(r, m, k, d, out_hw=hw, margin=cfg.crop_margin)
    if depth is None:
        return jax.vmap(lambda r, m, k: crop_view(r, m, k, None, out_hw=hw,
                                                  margin=cfg.crop_margin))(rgb, mask, K)
    return jax.vmap(f)(rgb, mask, K, depth)


def _predict_depth(params, crop, raw_depth, cfg: PipelineConfig):
    """Metric depth of a batch of crops ``[B, s, s]`` (metres) and a per-image flag of
    whether the raw-depth prior was used."""
    from singref6d_jax.models import singref_depth

    rgb = jnp.clip(crop.rgb / 255.0, 0.0, 1.0)
    depth, prior_used = singref_depth.predict_depth_traced(
        {"depth": params["depth"], "scaler": params["scaler"]}, cfg.depth_model, rgb,
        depth_prior=raw_depth if cfg.depth_prior else None)
    return depth, prior_used


def _encode_side(params, rgb, mask, K, depth, cfg: PipelineConfig):
    """Crop + depth + 3-D points (+ LoFTR features) of one side of the batch (traceable)."""
    crop = _crop(rgb, mask, K, depth, cfg)
    if cfg.depth == "oracle":
        d = crop.depth
        prior_used = jnp.zeros(rgb.shape[:1], bool)
    else:
        d, prior_used = _predict_depth(params, crop, crop.depth, cfg)
    d = jnp.where(jnp.isfinite(d) & (d > 0), d, 0.0)
    enc = {"rgb": crop.rgb, "mask": crop.mask, "K": crop.K, "box": crop.box,
           "crop_valid": crop.valid, "depth": d, "prior_used": prior_used,
           "points": backproject_depth(d, crop.K)}
    if cfg.matcher == "loftr":
        from singref6d_jax.models.loftr import loftr

        enc["features"] = loftr.encode(params["matcher"], cfg.loftr, _gray(crop.rgb), d,
                                       crop.mask)
    return enc


def _gray(rgb):
    return (0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]) / 255.0


def _solve(key, m: Matches, q, r, T_ref, cfg: PipelineConfig):
    B = T_ref.shape[0]
    keys = jax.random.split(key, B)
    qp = jax.vmap(lambda k, mm, dq, dr, Kq, Kr, T: pose_from_matches(k, mm, dq, dr, Kq, Kr, T,
                                                                      cfg.ransac))(
        keys, m, q["depth"], r["depth"], q["K"], r["K"], T_ref)
    valid = qp.solve.valid & q["crop_valid"] & r["crop_valid"]
    eye = jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), qp.T_q2r.shape)
    T_q2r = jnp.where(valid[:, None, None], qp.T_q2r, eye)
    T_query = jnp.where(valid[:, None, None], qp.T_query, T_ref)
    s = cfg.crop_size
    out = {
        "T_query": T_query, "T_q2r": T_q2r, "valid": valid,
        "inliers": qp.solve.inliers & valid[:, None],
        "num_inliers": jnp.where(valid, qp.solve.num_inliers, 0),
        "matches": Matches(uncrop_points(m.kpts0, q["box"], (s, s)),
                           uncrop_points(m.kpts1, r["box"], (s, s)), m.score, m.valid),
        "matches_crop": m,
        "depth_query": q["depth"], "depth_ref": r["depth"],
        "K_query_crop": q["K"], "K_ref_crop": r["K"],
        "box_query": q["box"], "box_ref": r["box"],
        "prior_used_query": q["prior_used"], "prior_used_ref": r["prior_used"],
    }
    return out


def _broadcast_ref(r: dict, B: int) -> dict:
    def bc(a):
        if a.shape[0] == B:
            return a
        return jnp.broadcast_to(a, (B,) + a.shape[1:])
    return jax.tree_util.tree_map(bc, r)


@partial(jax.jit, static_argnames=("cfg",))
def _encode_jit(params, rgb, mask, K, depth, cfg):
    TRACE_COUNT["crop"] += 1
    return _encode_side(params, rgb, mask, K, depth, cfg)


@partial(jax.jit, static_argnames=("cfg",))
def _core_loftr(params, q_in, ref, T_ref, key, cfg):
    """One jit: query crop -> depth -> LoFTR features -> matching against the encoded
    reference -> pose."""
    from singref6d_jax.models.loftr import loftr

    TRACE_COUNT["core"] += 1
    q = _encode_side(params, *q_in, cfg)
    B = T_ref.shape[0]
    ref = _broadcast_ref(ref, B)
    m = loftr.match_encoded(params["matcher"], cfg.loftr, q["features"], ref["features"],
                            q["mask"], ref["mask"])
    return _solve(key, m, q, ref, T_ref, cfg)


@partial(jax.jit, static_argnames=("cfg",))
def _pose_jit(key, m, q, r, T_ref, cfg):
    TRACE_COUNT["pose"] += 1
    return _solve(key, m, q, _broadcast_ref(r, T_ref.shape[0]), T_ref, cfg)


def _key(k):
    return jax.random.PRNGKey(0) if k is None else k


def encode_reference(params: Optional[Mapping], ref_batch: Mapping,
                     config: PipelineConfig) -> dict:
    """Encode reference views once: crop, depth, 3-D points and (LoFTR) backbone features.

    Args:
      params: the param tree (``None`` is fine for ``depth="oracle"``, ``matcher="sift"``).
      ref_batch: ``ref_rgb``, ``ref_mask``, ``K_ref`` (and ``ref_depth`` for oracle depth /
        the depth prior), batch ``B_ref`` (1 to serve any query batch, or equal to it).
    Returns:
      a dict of arrays (a pytree) to pass as ``infer(..., ref_cache=...)``.
    """
    b = validate_batch({**ref_batch, "T_ref": np.tile(np.eye(4, dtype=np.float32),
                                                      (len(ref_batch["ref_rgb"]), 1, 1))},
                       config, with_query=False, with_ref=True)
    return _encode_jit(params, b["ref_rgb"], b["ref_mask"], b["K_ref"], b.get("ref_depth"),
                       config)


def infer(params: Optional[Mapping], batch: Mapping, config: PipelineConfig = None,
          ref_cache: Optional[dict] = None) -> dict:
    """Estimate query poses for a batch of (query, reference) pairs.

    Args:
      params: ``{"depth": ..., "scaler": ..., "matcher": ...}`` (see
        :func:`singref6d_jax.load_params`); parts not used by ``config`` may be absent.
      batch: ``query_rgb``, ``ref_rgb`` ``[B, H, W, 3]`` uint8; ``query_mask``, ``ref_mask``
        ``[B, H, W]`` bool; ``K_query``, ``K_ref`` ``[B, 3, 3]``; ``T_ref`` ``[B, 4, 4]``
        (object -> reference camera, metres); optional ``query_depth``/``ref_depth``
        ``[B, H, W]`` metres and ``key`` (PRNG key, default ``PRNGKey(0)``). With
        ``ref_cache`` the ``ref_*`` entries (except ``T_ref``) may be omitted.
      config: :class:`PipelineConfig` (static).
      ref_cache: output of :func:`encode_reference` (batch 1 or ``B``).
    Returns:
      dict: ``T_query`` ``[B, 4, 4]`` (object -> query camera; equals ``T_ref`` where not
      valid), ``T_q2r`` ``[B, 4, 4]`` (identity where not valid), ``valid`` ``[B]``,
      ``matches`` (:class:`Matches` in full-image pixels of each image, ``[B, N]``),
      ``matches_crop`` (crop pixels), ``inliers`` ``[B, N]``, ``num_inliers`` ``[B]``,
      ``depth_query``/``depth_ref`` ``[B, s, s]`` crop depth maps (metres) with their crop
      intrinsics ``K_query_crop``/``K_ref_crop`` and boxes ``box_query``/``box_ref``.
      ``valid`` is False when a mask is empty, the depth has no valid pixels at the
      matches, or RANSAC finds no consistent pose; poses are never NaN.
    """
    if config is None:
        raise ValueError("config: got None, expected a PipelineConfig")
    if ref_cache is None:
        b = validate_batch(batch, config)
    else:
        b = validate_batch(batch, config, with_ref=False)
        T = np.asarray(_req(batch, "T_ref"))
        B = b["query_rgb"].shape[0]
        if T.shape != (B, 4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_ref: got shape {T.shape}, expected finite {(B, 4, 4)}")
        nb = int(ref_cache["depth"].shape[0])
        if nb not in (1, B):
            raise ValueError(f"ref_cache: got batch {nb}, expected 1 or {B} (the query batch)")
        b["T_ref"] = T.astype(np.float32)
    key = _key(b["key"])
    q_in = (b["query_rgb"], b["query_mask"], b["K_query"], b.get("query_depth"))
    if config.matcher == "loftr":
        # the reference is always encoded by the same compiled program, so a cached
        # reference gives bit-identical results to an uncached one of the same batch
        ref = ref_cache if ref_cache is not None else _encode_jit(
            params, b["ref_rgb"], b["ref_mask"], b["K_ref"], b.get("ref_depth"), config)
        return _core_loftr(params, q_in, ref, b["T_ref"], key, config)
    # SIFT: jitted encode -> host OpenCV matching on the crops -> jitted pose
    q = _encode_jit(params, *q_in, config)
    r = ref_cache if ref_cache is not None else _encode_jit(
        params, b["ref_rgb"], b["ref_mask"], b["K_ref"], b.get("ref_depth"), config)
    B = b["query_rgb"].shape[0]
    r = _broadcast_ref(r, B)
    q_rgb = np.asarray(jnp.clip(jnp.round(q["rgb"]), 0, 255)).astype(np.uint8)
    r_rgb = np.asarray(jnp.clip(jnp.round(r["rgb"]), 0, 255)).astype(np.uint8)
    q_mask, r_mask = np.asarray(q["mask"]), np.asarray(r["mask"])
    ms = [sift_match(q_rgb[i], r_rgb[i], q_mask[i], r_mask[i], config.sift) for i in range(B)]
    m = Matches(*[jnp.stack([getattr(x, f) for x in ms]) for f in Matches._fields])
    return _pose_jit(key, m, q, r, b["T_ref"], config)
