"""``infer(params, batch)``: the whole SingRef6D pipeline, batched and jit-compiled.

Steps for each (query, reference) pair of a batch, in the paper's order (§3, Fig. 2):

1. metric depth of both FULL frames — the learned SingRef6D depth model (frozen
   Depth-Anything-V2 + token scalers + dynamic scale layer, with the official
   preprocessing the trainer uses), optionally refined by a raw-depth prior, or the
   ``query_depth`` / ``ref_depth`` given in the batch ("oracle", the paper's GT-depth rows);
2. one ROI crop of RGB, mask, depth and intrinsics together around the object mask,
   resized to ``crop_size`` x ``crop_size`` (:mod:`singref6d_jax.roi`);
3. matching inside the crop masks — depth-aware LoFTR, or the SIFT baseline;
4. back-projection of the matches with the crop depth and crop intrinsics;
5. RANSAC (weighted Procrustes) -> ``T_q2r``, each hypothesis checked densely against both
   crops' depth, masks and intensities (:mod:`singref6d_jax.verify`, beyond the paper;
   ``verify=None`` for match-only RANSAC); ``T_query = inv(T_q2r) @ T_ref``. Every pair
   gets a ``status`` (:mod:`singref6d_jax.status`) and a ``confidence``. Predicted depth
   errs: with ``depth_error > 0`` (the learned depth's default) the thresholds grow with
   the depth's stated error and a valid pose is refined as a bounded similarity, the
   reference's metric anchoring the query's scale (``scale_q2r``).

The batch runs as separately compiled stages with no host round-trip between them (arrays
stay on the device): the encoding of each side (full-frame depth -> crop -> LoFTR features;
one program per frame shape, the same for query and reference, :func:`encode_reference`),
the LoFTR matching of the encoded crops, and the pose stage (back-projection -> RANSAC ->
pose), each batched over pairs. The query and a reference of the same frame size run one
compiled encoding; the pose stage depends only on the crop size, the RANSAC and verification
settings (its acceptance thresholds are values) and the number of match slots, so it is
shared by pipelines that differ elsewhere; and a cached reference gives bit-identical results
to an uncached one. SIFT runs on the host (OpenCV) between the encoding and the pose stage.

A reference can be encoded once (:func:`encode_reference`) and reused for many queries:
its crop, crop depth and (for LoFTR) backbone features are cached, so it is
depth-estimated once.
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
from singref6d_jax.geometry import check_intrinsics, check_rigid_pose
from singref6d_jax.matching.padded import Matches
from singref6d_jax.matching.sift import SiftConfig, sift_match
from singref6d_jax import precision as _precision
from singref6d_jax import status as st
from singref6d_jax.pose import RansacConfig
from singref6d_jax.verify import VerifyConfig, split_thresholds
from singref6d_jax.roi import crop_view, luma, uncrop_points

__all__ = ["PipelineConfig", "infer", "encode_reference", "validate_batch"]

DEPTH_SOURCES = ("learned", "oracle")
MATCHERS = ("loftr", "sift")
# the relative depth error the pose stage models for the learned depth by default (the
# paper's fine-tuned depth: Abs.Rel. 3.9 % on Toyota-Light, 8.2 % on REAL275)
LEARNED_DEPTH_ERROR = 0.03


@dataclass(frozen=True)
class PipelineConfig:
    """Static pipeline settings (hashable).

    depth: ``"learned"`` (needs ``params["depth"]``/``params["scaler"]`` and
      ``depth_model``) or ``"oracle"`` (uses ``query_depth``/``ref_depth`` of the batch).
    matcher: ``"loftr"`` (needs ``params["matcher"]`` and ``loftr``) or ``"sift"``.
    depth_prior: with ``depth="learned"``, refine the prediction with the raw depth in the
      batch (the paper's optional depth prior) when it is present.
    crop_size, crop_margin: ROI crop side (pixels) and margin (fraction of the box side).
    ransac: :class:`~singref6d_jax.pose.RansacConfig` (hypotheses and acceptance).
    verify: :class:`~singref6d_jax.verify.VerifyConfig` of the dense verification of the
      pose hypotheses against both views' depth and masks (beyond the paper), or ``None``
      for match-only RANSAC (the paper's pose stage).
    sift: :class:`~singref6d_jax.matching.sift.SiftConfig` for the SIFT matcher.
    depth_model: ``SingRefDepthConfig`` of the learned depth model.
    loftr: ``LoFTRConfig`` of the matcher.
    depth_error: the relative error of both views' depth that the pose stage models
      (a fraction of the depth; :func:`singref6d_jax.correspondence.pose_from_matches`):
      inlier threshold and dense-check tolerance grow with it, and a valid pose is refined
      as a bounded similarity (relative scale, returned as ``scale_q2r``) with the matches'
      reprojection and epipolar residuals beside the 3-D ones. ``None`` (default): 0 for
      ``depth="oracle"`` (exact depth: none of it runs) and :data:`LEARNED_DEPTH_ERROR` (0.03) for
      ``depth="learned"`` (the paper's fine-tuned depth: Abs.Rel. 3.9 % on Toyota-Light).
      Give it for depth from elsewhere (e.g. an oracle path fed predicted depth).
    min_mask_pixels: a pair whose query or reference mask (full frame) has fewer pixels than
      this comes back ``valid=False`` with status ``mask_too_small``: an object of a few
      pixels carries no pose (its crop is an upsampled blob whose matches and depth say
      nothing about the rotation). 64 pixels is an 8x8 patch; the synthetic objects cover
      2,000-20,000 pixels at 640x480.
    precision: ``None`` (keep the compute dtypes of ``depth_model`` and ``loftr`` as given;
      their default is float32) or a :mod:`~singref6d_jax.precision` policy ``"float32"`` /
      ``"bfloat16"`` / ``"auto"`` (bf16 where the backend has native bf16, see
      :func:`singref6d_jax.precision.resolve`), resolved here, at construction, and written
      into both: DAv2 + token scalers (``depth_model.depth.dtype``) and LoFTR
      (``loftr.compute_dtype``). Geometry, RANSAC, verification and losses are float32 always.
    """
    depth: str = "learned"
    matcher: str = "loftr"
    depth_prior: bool = False
    crop_size: int = 256
    crop_margin: float = 0.1
    ransac: RansacConfig = field(default_factory=lambda: RansacConfig(inlier_threshold=0.01))
    verify: Optional[VerifyConfig] = field(default_factory=VerifyConfig)
    sift: SiftConfig = field(default_factory=lambda: SiftConfig(num_slots=1024))
    depth_model: Any = None
    loftr: Any = None
    min_mask_pixels: int = 64
    depth_error: Optional[float] = None
    precision: Optional[str] = None

    def __post_init__(self):
        if self.precision is not None:
            dt = _precision.resolve(_precision.check_policy(self.precision, "precision"))
            if self.depth_model is not None:
                object.__setattr__(self, "depth_model", self.depth_model.replace(
                    depth=self.depth_model.depth.replace(dtype=dt)))
            if self.loftr is not None:
                object.__setattr__(self, "loftr", dataclasses.replace(self.loftr, compute_dtype=dt))
        if self.depth not in DEPTH_SOURCES:
            raise ValueError(f"depth: got {self.depth!r}, expected one of {DEPTH_SOURCES}")
        if self.matcher not in MATCHERS:
            raise ValueError(f"matcher: got {self.matcher!r}, expected one of {MATCHERS}")
        if self.depth_error is None:
            object.__setattr__(self, "depth_error",
                               0.0 if self.depth == "oracle" else LEARNED_DEPTH_ERROR)
        if not (isinstance(self.depth_error, (int, float)) and 0.0 <= self.depth_error < 0.5):
            raise ValueError(f"depth_error: got {self.depth_error!r}, expected a fraction of "
                             "the depth in [0, 0.5) or None (by the depth source)")
        object.__setattr__(self, "depth_error", float(self.depth_error))
        if not isinstance(self.min_mask_pixels, int) or self.min_mask_pixels < 1:
            raise ValueError(f"min_mask_pixels: got {self.min_mask_pixels!r}, expected an int "
                             ">= 1 (pixels of the full-frame mask)")
        if self.crop_size < 16 or self.crop_size % 8:
            raise ValueError(f"crop_size: got {self.crop_size}, expected a multiple of 8 >= 16")
        if self.depth == "learned" and self.depth_model is None:
            raise ValueError("depth_model: got None, expected a SingRefDepthConfig for "
                             "depth='learned' (or use depth='oracle')")
        if self.matcher == "loftr" and self.loftr is None:
            raise ValueError("loftr: got None, expected a LoFTRConfig for matcher='loftr' "
                             "(or use matcher='sift')")

    def replace(self, **kw) -> "PipelineConfig":
        if "depth" in kw and "depth_error" not in kw and kw["depth"] != self.depth:
            kw["depth_error"] = None          # the new depth source's default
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
    ``key``: one PRNG key for the batch, ``jax.random.key(seed)`` or
    ``jax.random.PRNGKey(seed)`` (uint32 ``[2]``), not a bare int seed and not one key per
    pair (``None``: ``PRNGKey(0)``). Raises ``ValueError`` naming the key, what it got and
    what was expected.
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
        out["T_ref"] = check_rigid_pose(T, "T_ref")
    out["key"] = _check_key(batch.get("key"))
    return out


def _check_key(k):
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


# ----------------------------------------------------------------------------- stages

def _crop(rgb, mask, K, depth, cfg: PipelineConfig):
    hw = (cfg.crop_size, cfg.crop_size)
    return jax.vmap(lambda r, m, k, d: crop_view(r, m, k, d, out_hw=hw,
                                                 margin=cfg.crop_margin))(rgb, mask, K, depth)


def _predict_depth(params, rgb, raw_depth, cfg: PipelineConfig):
    """Metric depth of full frames ``rgb`` ``[B, H, W, 3]`` uint8 -> ``[B, H, W]`` metres, and
    a per-image flag of whether the raw-depth prior was used.

    The same function the trainer applies (``singref_depth.predict_depth``): the official
    Depth-Anything-V2 preprocessing of the whole frame (shorter side to
    ``depth_model.depth.input_size`` = 518, multiples of 14, cubic), the frozen DAv2 with the
    token scalers and the dynamic scale layer, align-corners bilinear back to ``H x W``."""
    from singref6d_jax.models import singref_depth

    depth, prior_used = singref_depth.predict_depth_traced(
        {"depth": params["depth"], "scaler": params["scaler"]}, cfg.depth_model, rgb,
        depth_prior=raw_depth if cfg.depth_prior else None)
    return depth, prior_used


def _encode_side(params, rgb, mask, K, depth, cfg: PipelineConfig):
    """One side of the batch (traceable): metric depth of the FULL frames (learned, or the
    batch's depth for ``depth="oracle"``), then one ROI crop of RGB, mask, depth and K
    together, then (LoFTR) the backbone features of the crop.

    Depth comes before the crop as in the paper (§3, Fig. 2 A -> B): a monocular metric
    model reads scale from the apparent size and the context of the whole image, the
    distribution its token scalers are trained on (``scripts/train.py`` trains on full
    640x480 frames with the same preprocessing)."""
    if cfg.depth == "oracle":
        full = depth
        prior_used = jnp.zeros(rgb.shape[:1], bool)
    else:
        full, prior_used = _predict_depth(params, rgb, depth, cfg)
    full = jnp.where(jnp.isfinite(full) & (full > 0), full, 0.0)
    crop = _crop(rgb, mask, K, full, cfg)
    d = crop.depth
    enc = {"rgb": crop.rgb, "mask": crop.mask, "K": crop.K, "box": crop.box,
           "crop_valid": crop.valid, "depth": d, "prior_used": prior_used,
           "mask_pixels": jnp.sum(mask, (1, 2)).astype(jnp.int32)}
    if cfg.matcher == "loftr":
        from singref6d_jax.models.loftr import loftr

        enc["features"] = loftr.encode(params["matcher"], cfg.loftr, _gray(crop.rgb), d,
                                       crop.mask)
    return enc


def _gray(rgb):
    return luma(rgb) / 255.0


def _solve(key, m: Matches, q, r, T_ref, values, cfg: PipelineConfig):
    thresholds = values["verify"]
    B = T_ref.shape[0]
    keys = jax.random.split(key, B)
    qp = jax.vmap(lambda k, mm, dq, dr, Kq, Kr, T, mq, mr, gq, gr: pose_from_matches(
        k, mm, dq, dr, Kq, Kr, T, cfg.ransac, mask_q=mq, mask_r=mr, gray_q=gq, gray_r=gr,
        verify=cfg.verify, verify_thresholds=thresholds, depth_error=cfg.depth_error))(
        keys, m, q["depth"], r["depth"], q["K"], r["K"], T_ref, q["mask"], r["mask"],
        _gray(q["rgb"]), _gray(r["rgb"]))
    # the first failing stage, in pipeline order
    empty = ~q["crop_valid"] | ~r["crop_valid"]
    small = ((q["mask_pixels"] < values["min_mask_pixels"])
             | (r["mask_pixels"] < values["min_mask_pixels"]))
    outside = ~jnp.any(q["mask"], (1, 2)) | ~jnp.any(r["mask"], (1, 2))
    status = jnp.where(outside, st.CROP_OUTSIDE_IMAGE, qp.solve.status)
    status = jnp.where(empty, st.EMPTY_MASK, jnp.where(small, st.MASK_TOO_SMALL, status))
    valid = qp.solve.valid & (status == st.OK)
    eye = jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), qp.T_q2r.shape)
    T_q2r = jnp.where(valid[:, None, None], qp.T_q2r, eye)
    T_query = jnp.where(valid[:, None, None], qp.T_query, T_ref)
    s = cfg.crop_size
    out = {
        "T_query": T_query, "T_q2r": T_q2r, "valid": valid,
        "scale_q2r": jnp.where(valid, qp.scale, 1.0),
        "status": status.astype(jnp.int32),
        "confidence": jnp.where(valid, qp.solve.confidence, 0.0),
        "inliers": qp.solve.inliers & valid[:, None],
        "num_inliers": jnp.where(valid, qp.solve.num_inliers, 0),
        "matches": Matches(uncrop_points(m.kpts0, q["box"], (s, s)),
                           uncrop_points(m.kpts1, r["box"], (s, s)), m.score, m.valid),
        "matches_crop": m,
        "points_query": qp.p_query, "points_ref": qp.p_ref, "point_valid": qp.point_valid,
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


_ENCODING_RANSAC, _ENCODING_SIFT = RansacConfig(), SiftConfig()


def _encoding(cfg: PipelineConfig) -> PipelineConfig:
    """``cfg`` with the settings the encoding never reads (RANSAC, verification, SIFT) at
    fixed values: pipelines that differ only in their pose stage or SIFT settings share one
    compiled encoding program."""
    return cfg.replace(ransac=_ENCODING_RANSAC, verify=None, sift=_ENCODING_SIFT,
                       depth_error=0.0, min_mask_pixels=64)


@partial(jax.jit, static_argnames=("cfg",))
def _encode_jit(params, rgb, mask, K, depth, cfg):
    return _encode_side(params, rgb, mask, K, depth, cfg)


def _encode(params, rgb, mask, K, depth, cfg):
    """One side of the batch through the compiled encoding of ``_encoding(cfg)``."""
    return _encode_jit(params, rgb, mask, K, depth, _encoding(cfg))


def _pose_program(cfg: PipelineConfig):
    """``(program config, values)`` of the pose stage: ``cfg`` reduced to what the pose
    stage reads (crop size, RANSAC, verification, the modelled depth error), the rest at
    fixed values, with the verification's acceptance thresholds
    (:func:`singref6d_jax.verify.split_thresholds`) and ``min_mask_pixels`` passed as
    values: pipelines that differ only in their depth, matcher or thresholds share one
    compiled pose program."""
    v, thresholds = (None, None) if cfg.verify is None else split_thresholds(cfg.verify)
    values = {"verify": thresholds, "min_mask_pixels": np.int32(cfg.min_mask_pixels)}
    program = PipelineConfig(depth="oracle", matcher="sift", crop_size=cfg.crop_size,
                             ransac=cfg.ransac, verify=v, depth_error=cfg.depth_error)
    return program, values


@partial(jax.jit, static_argnames=("cfg",))
def _match_jit(params, q_features, r_features, q_mask, r_mask, cfg):
    """LoFTR matching of two encoded crop batches (``cfg``: the ``LoFTRConfig``)."""
    from singref6d_jax.models.loftr import loftr

    return loftr.match_encoded(params, cfg, q_features, r_features, q_mask, r_mask)


@partial(jax.jit, static_argnames=("cfg",))
def _pose_jit(key, m, q, r, T_ref, thresholds, cfg):
    return _solve(key, m, q, r, T_ref, thresholds, cfg)


def _pose_inputs(enc: dict) -> dict:
    """An encoding without its LoFTR features (the pose stage does not read them)."""
    return {k: v for k, v in enc.items() if k != "features"}


def _key(k):
    """The key the jitted stages get: a raw key of the default implementation, so that
    ``None``, ``PRNGKey(seed)`` and ``key(seed)`` (same bits) run one compiled program; a
    typed key of another implementation is passed as it is."""
    if k is None:
        return jax.random.PRNGKey(0)
    if jax.dtypes.issubdtype(k.dtype, jax.dtypes.prng_key) and \
            jax.random.key_impl(k) == jax.random.key_impl(jax.random.key(0)):
        return jax.random.key_data(k)
    return k


def encode_reference(params: Optional[Mapping], ref_batch: Mapping,
                     config: PipelineConfig) -> dict:
    """Encode reference views once: full-frame depth, the crop (RGB, mask, depth, K) and
    (LoFTR) the crop's backbone features.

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
    return _encode(params, b["ref_rgb"], b["ref_mask"], b["K_ref"], b.get("ref_depth"), config)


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
      valid), ``T_q2r`` ``[B, 4, 4]`` (identity where not valid; it maps ``scale_q2r``
      times the query's crop points onto the reference's), ``scale_q2r`` ``[B]`` (the
      relative scale of the query depth to the reference depth estimated with the pose
      when ``depth_error > 0``; 1 otherwise and where not valid), ``valid`` ``[B]``,
      ``matches`` (:class:`Matches` in full-image pixels of each image, ``[B, N]``),
      ``matches_crop`` (crop pixels), ``inliers`` ``[B, N]``, ``num_inliers`` ``[B]``,
      ``depth_query``/``depth_ref`` ``[B, s, s]`` crop depth maps (metres; the full-frame
      prediction cropped) with their crop intrinsics ``K_query_crop``/``K_ref_crop`` and
      boxes ``box_query``/``box_ref``; ``points_query``/``points_ref`` ``[B, N, 3]`` and
      ``point_valid`` ``[B, N]``: the 3-D correspondences given to RANSAC (each camera's
      frame, metres); ``status`` ``[B]`` int32 (:mod:`singref6d_jax.status`; ``0 = ok``,
      the only code with ``valid``; ``status_names(out["status"])`` gives the names) and
      ``confidence`` ``[B]`` in [0, 1] (the dense verification score, or the inlier
      fraction with ``verify=None``; 0 where not valid). Poses are never NaN.
    Raises:
      ValueError naming the argument for malformed input, including intrinsics that are not
      pinhole matrices with positive focal lengths and ``T_ref`` that is not rigid.
    """
    if config is None:
        raise ValueError("config: got None, expected a PipelineConfig")
    if ref_cache is None:
        b = validate_batch(batch, config)
    else:
        b = validate_batch(batch, config, with_ref=False)
        T = np.asarray(_req(batch, "T_ref"))
        B = b["query_rgb"].shape[0]
        if T.shape != (B, 4, 4):
            raise ValueError(f"T_ref: got shape {T.shape}, expected {(B, 4, 4)}")
        T = check_rigid_pose(T, "T_ref")
        nb = int(ref_cache["depth"].shape[0])
        if nb not in (1, B):
            raise ValueError(f"ref_cache: got batch {nb}, expected 1 or {B} (the query batch)")
        b["T_ref"] = T
    key = _key(b["key"])
    B = b["query_rgb"].shape[0]
    q_in = (b["query_rgb"], b["query_mask"], b["K_query"], b.get("query_depth"))
    program, thresholds = _pose_program(config)
    # the reference is always encoded by the same compiled program as the query, so a cached
    # reference gives bit-identical results to an uncached one
    q = _encode(params, *q_in, config)
    r = ref_cache if ref_cache is not None else _encode(
        params, b["ref_rgb"], b["ref_mask"], b["K_ref"], b.get("ref_depth"), config)
    # a batch-1 cache is broadcast here, outside the jit: the programs are those of an
    # uncached batch, and a cached reference gives the same bits as an uncached one
    r = _broadcast_ref(r, B)
    if config.matcher == "loftr":
        m = _match_jit(params["matcher"], q["features"], r["features"], q["mask"], r["mask"],
                       config.loftr)
    else:
        # SIFT: host OpenCV matching on the crops
        q_rgb = np.asarray(jnp.clip(jnp.round(q["rgb"]), 0, 255)).astype(np.uint8)
        r_rgb = np.asarray(jnp.clip(jnp.round(r["rgb"]), 0, 255)).astype(np.uint8)
        q_mask, r_mask = np.asarray(q["mask"]), np.asarray(r["mask"])
        ms = [sift_match(q_rgb[i], r_rgb[i], q_mask[i], r_mask[i], config.sift)
              for i in range(B)]
        m = Matches(*[jnp.stack([getattr(x, f) for x in ms]) for f in Matches._fields])
    return _pose_jit(key, m, _pose_inputs(q), _pose_inputs(r), b["T_ref"], thresholds, program)
