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
depth-estimated once. A batch sharded over a ``"data"`` mesh of devices (and processes)
runs data-parallel, each device's rows as a one-device call on them
(:mod:`singref6d_jax.sharding`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from functools import partial
from typing import Any, Mapping, Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import PartitionSpec as P

from singref6d_jax.batch import check_key, check_pair_keys, program_key, validate_batch
from singref6d_jax.correspondence import pose_from_matches
from singref6d_jax.geometry import check_rigid_pose
from singref6d_jax.matching.padded import Matches
from singref6d_jax.matching.sift import SiftConfig, sift_match
from singref6d_jax import precision as _precision
from singref6d_jax import sharding as _sh
from singref6d_jax import status as st
from singref6d_jax.pose import RansacConfig
from singref6d_jax.verify import VerifyConfig, split_thresholds
from singref6d_jax.registration import REGISTRATIONS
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
      inlier threshold and dense-check tolerance grow with it, a match-supported pose passes
      the dense check from ``VerifyConfig.depth_error_min_score``, and a valid pose is refined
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
    registration: ``"ransac"`` (our weighted-Procrustes RANSAC, the default) or
      ``"pointdsc"`` (the paper's learned registration, :mod:`singref6d_jax.models.pointdsc`;
      needs ``params["pointdsc"]`` and ``pointdsc``): with ``verify=None`` PointDSC's pose
      is the answer (status and confidence as RANSAC's: the acceptance rules of
      ``pointdsc``, the inlier fraction); with ``verify`` its refined pose and best seeds
      join RANSAC's hypotheses in the dense check.
    pointdsc: ``PointDSCConfig`` of the PointDSC weights (read from their sidecar by
      :func:`singref6d_jax.load_params`).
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
    registration: str = "ransac"
    pointdsc: Any = None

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
        if self.registration not in REGISTRATIONS:
            raise ValueError(f"registration: got {self.registration!r}, expected one of "
                             f"{REGISTRATIONS}")
        if self.registration == "pointdsc" and self.pointdsc is None:
            raise ValueError("pointdsc: got None, expected a PointDSCConfig for "
                             "registration='pointdsc' (singref6d_jax.load_params("
                             "pointdsc_weights=...) reads it from the weights)")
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


def _solve(keys, m: Matches, q, r, T_ref, values, cfg: PipelineConfig):
    """The pose stage of a batch (traceable): ``keys`` one PRNG key per pair."""
    thresholds = values["verify"]
    register = None
    if cfg.registration == "pointdsc":
        from singref6d_jax.models import pointdsc

        def one_pair(s, d, ok):
            out = pointdsc.apply(values["pointdsc"], cfg.pointdsc, s[None], d[None], ok[None])
            return jax.tree_util.tree_map(lambda a: a[0], out)
        register = one_pair
    qp = jax.vmap(lambda k, mm, dq, dr, Kq, Kr, T, mq, mr, gq, gr: pose_from_matches(
        k, mm, dq, dr, Kq, Kr, T, cfg.ransac, mask_q=mq, mask_r=mr, gray_q=gq, gray_r=gr,
        verify=cfg.verify, verify_thresholds=thresholds, depth_error=cfg.depth_error,
        register=register))(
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
                       depth_error=0.0, min_mask_pixels=64, registration="ransac",
                       pointdsc=None)


def _per_device(fn, sharding, n_batched: int, n_replicated: int):
    """``fn`` (arguments: ``n_batched`` batch-first trees, then ``n_replicated`` trees) as it
    runs on a batch sharded ``sharding``: on each device over the rows it holds, with no
    communication (``shard_map``; outputs batch-first, sharded alike), so a pair's result
    never depends on the other rows or the number of devices. ``sharding=None``: ``fn``."""
    if sharding is None:
        return fn
    spec = P(_sh.DATA_AXIS)
    return jax.shard_map(fn, mesh=sharding.mesh,
                         in_specs=(spec,) * n_batched + (P(),) * n_replicated,
                         out_specs=spec, check_vma=False)


@partial(jax.jit, static_argnames=("cfg", "sharding"))
def _encode_jit(params, rgb, mask, K, depth, cfg, sharding=None):
    fn = _per_device(lambda rgb, mask, K, depth, params: _encode_side(params, rgb, mask, K,
                                                                      depth, cfg),
                     sharding, 4, 1)
    return fn(rgb, mask, K, depth, params)


def _encode(params, rgb, mask, K, depth, cfg, sharding=None):
    """One side of the batch through the compiled encoding of ``_encoding(cfg)``
    (``sharding``: the batch's ``P("data")`` sharding when it is spread over a mesh)."""
    return _encode_jit(params, rgb, mask, K, depth, _encoding(cfg), sharding)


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
                             ransac=cfg.ransac, verify=v, depth_error=cfg.depth_error,
                             registration=cfg.registration, pointdsc=cfg.pointdsc)
    return program, values


def _pose_values(values: dict, params: Optional[Mapping], cfg: PipelineConfig) -> dict:
    """The pose stage's values with the PointDSC weights when ``cfg`` registers with them."""
    if cfg.registration != "pointdsc":
        return values
    if not params or "pointdsc" not in params:
        raise ValueError("params: no 'pointdsc' entry, expected the PointDSC variables for "
                         "registration='pointdsc' (singref6d_jax.load_params("
                         "pointdsc_weights=...))")
    return {**values, "pointdsc": params["pointdsc"]}


@partial(jax.jit, static_argnames=("cfg", "sharding"))
def _match_jit(params, q_features, r_features, q_mask, r_mask, cfg, sharding=None):
    """LoFTR matching of two encoded crop batches (``cfg``: the ``LoFTRConfig``)."""
    from singref6d_jax.models.loftr import loftr

    fn = _per_device(lambda qf, rf, qm, rm, p: loftr.match_encoded(p, cfg, qf, rf, qm, rm),
                     sharding, 4, 1)
    return fn(q_features, r_features, q_mask, r_mask, params)


@partial(jax.jit, static_argnames=("cfg", "sharding", "pair_keys"))
def _pose_jit(key, m, q, r, T_ref, thresholds, cfg, sharding=None, pair_keys=False):
    """The pose stage; ``key``: one key split into one per pair, or (``pair_keys``) the
    pairs' own keys."""
    keys = key if pair_keys else jax.random.split(key, T_ref.shape[0])
    fn = _per_device(lambda k, m, q, r, T, v: _solve(k, m, q, r, T, v, cfg), sharding, 5, 1)
    return fn(keys, m, q, r, T_ref, thresholds)


def _pose_inputs(enc: dict) -> dict:
    """An encoding without its LoFTR features (the pose stage does not read them)."""
    return {k: v for k, v in enc.items() if k != "features"}


def _validate_sharded(batch: Mapping, cfg: PipelineConfig, mesh, *, ref_only=False,
                      **kw) -> dict:
    """:func:`validate_batch` of a batch sharded over ``mesh``: this process's rows are
    checked on the host and put back as global arrays of the same ``P("data")`` sharding
    (the key as given)."""
    arrays = {k: v for k, v in batch.items()
              if v is not None and k not in ("key", "pair_keys")}
    first = "query_rgb" if kw.get("with_query", True) else "ref_rgb"
    if first not in arrays:
        return validate_batch(batch, cfg, **kw)       # its error names the missing key
    B = int(arrays[first].shape[0])
    local = {k: _sh.local_data(v) for k, v in arrays.items()}
    if ref_only:
        local["T_ref"] = np.tile(np.eye(4, dtype=np.float32), (len(local["ref_rgb"]), 1, 1))
    pk = _batch_pair_keys(batch, B)
    local = validate_batch({**local, "key": batch.get("key")}, cfg, **kw)
    local["pair_keys"] = pk
    if ref_only:
        del local["T_ref"]
    return {k: (_sh.from_local(v, mesh, B) if k not in ("key", "pair_keys") else v)
            for k, v in local.items()}


def _sharded_ref(r: dict, B: int, mesh) -> dict:
    """A reference cache on the batch's mesh: a cache already sharded on it is kept; a cache
    of host / one-device arrays (batch 1 or ``B``) is broadcast to ``B`` and sharded."""
    sh = _sh.data_sharding(mesh)

    def put(a):
        if isinstance(a, jax.Array) and a.sharding == sh and a.shape[0] == B:
            return a
        host = np.asarray(a)
        return _sh.shard_batch({"x": np.broadcast_to(host, (B,) + host.shape[1:])}, mesh)["x"]
    return jax.tree_util.tree_map(put, r)


def _sift_host(q: dict, r: dict, config: PipelineConfig, mesh) -> Matches:
    """SIFT (OpenCV, host) on the encoded crops; with a mesh, each process matches the rows of
    its devices and the matches go back sharded like the batch."""
    def local(a):
        return np.asarray(a) if mesh is None else _sh.local_data(a)
    q_rgb = np.clip(np.round(local(q["rgb"])), 0, 255).astype(np.uint8)
    r_rgb = np.clip(np.round(local(r["rgb"])), 0, 255).astype(np.uint8)
    q_mask, r_mask = local(q["mask"]), local(r["mask"])
    ms = [sift_match(q_rgb[i], r_rgb[i], q_mask[i], r_mask[i], config.sift)
          for i in range(len(q_rgb))]
    fields = [np.stack([np.asarray(getattr(x, f)) for x in ms]) for f in Matches._fields]
    if mesh is None:
        return Matches(*[jnp.asarray(f) for f in fields])
    B = int(q["rgb"].shape[0])
    return Matches(*[_sh.from_local(f, mesh, B) for f in fields])


def encode_reference(params: Optional[Mapping], ref_batch: Mapping,
                     config: PipelineConfig) -> dict:
    """Encode reference views once: full-frame depth, the crop (RGB, mask, depth, K) and
    (LoFTR) the crop's backbone features.

    Args:
      params: the param tree (``None`` is fine for ``depth="oracle"``, ``matcher="sift"``).
      ref_batch: ``ref_rgb``, ``ref_mask``, ``K_ref`` (and ``ref_depth`` for oracle depth /
        the depth prior), batch ``B_ref`` (1 to serve any query batch, or equal to it).
        Arrays sharded over a ``"data"`` mesh (:func:`singref6d_jax.sharding.shard_batch`)
        are encoded on their devices and the cache comes back sharded alike.
    Returns:
      a dict of arrays (a pytree) to pass as ``infer(..., ref_cache=...)``.
    """
    mesh = _sh.batch_mesh(ref_batch)
    if mesh is not None and _one_program_per_process(mesh):
        return _per_process(lambda p, lb, _: encode_reference(p, lb, config), ref_batch, mesh,
                            params)
    if mesh is not None:
        b = _validate_sharded(ref_batch, config, mesh, ref_only=True, with_query=False)
        params = None if params is None else _sh.replicate(params, mesh)
        return _encode(params, b["ref_rgb"], b["ref_mask"], b["K_ref"], b.get("ref_depth"),
                       config, _sh.data_sharding(mesh))
    b = validate_batch({**ref_batch, "T_ref": np.tile(np.eye(4, dtype=np.float32),
                                                      (len(ref_batch["ref_rgb"]), 1, 1))},
                       config, with_query=False, with_ref=True)
    return _encode(params, b["ref_rgb"], b["ref_mask"], b["K_ref"], b.get("ref_depth"), config)


def infer(params: Optional[Mapping], batch: Mapping, config: PipelineConfig = None,
          ref_cache: Optional[dict] = None) -> dict:
    """Estimate query poses for a batch of (query, reference) pairs.

    Args:
      params: ``{"depth": ..., "scaler": ..., "matcher": ..., "pointdsc": ...}`` (see
        :func:`singref6d_jax.load_params`); parts not used by ``config`` may be absent.
      batch: ``query_rgb``, ``ref_rgb`` ``[B, H, W, 3]`` uint8; ``query_mask``, ``ref_mask``
        ``[B, H, W]`` bool; ``K_query``, ``K_ref`` ``[B, 3, 3]``; ``T_ref`` ``[B, 4, 4]``
        (object -> reference camera, metres); optional ``query_depth``/``ref_depth``
        ``[B, H, W]`` metres and ``key`` (PRNG key, default ``PRNGKey(0)``). With
        ``ref_cache`` the ``ref_*`` entries (except ``T_ref``) may be omitted.
      config: :class:`PipelineConfig` (static).
      ref_cache: output of :func:`encode_reference` (batch 1 or ``B``).

      Data parallel: a batch of arrays sharded over a ``"data"`` mesh
      (:func:`singref6d_jax.sharding.shard_batch`; a multi-process run's global arrays) runs
      on the mesh's devices and every output comes back sharded alike. Each device's rows
      give the results of a one-device call on those rows with the keys the batch gives
      them (``split(key, B)``; ``batch["pair_keys"]``, one key per pair, instead of
      ``key``): one SPMD program on accelerators, the one-device programs in turn on CPU
      (:func:`_one_program_per_process`). The parameters are replicated (pass them
      replicated, :func:`singref6d_jax.sharding.replicate`, to do it once).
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
    mesh = _sh.batch_mesh({k: v for k, v in batch.items()
                           if ref_cache is None or not k.startswith("ref_")})
    if ref_cache is not None and mesh is None and _sh.batch_mesh(ref_cache) is not None:
        raise ValueError("ref_cache: got arrays sharded over a mesh, expected the batch's "
                         "placement (host data or one device): shard the batch as well "
                         "(singref6d_jax.sharding.shard_batch)")
    if mesh is not None and _one_program_per_process(mesh):
        return _per_process(lambda p, lb, rc: infer(p, lb, config, rc), batch, mesh, params,
                            ref_cache)
    validate = validate_batch if mesh is None else partial(_validate_sharded, mesh=mesh)
    if ref_cache is None:
        b = validate(batch, config)
    else:
        b = validate({k: v for k, v in batch.items()
                      if k != "T_ref" and not k.startswith("ref_")}, config, with_ref=False)
        T = batch.get("T_ref")
        B = int(b["query_rgb"].shape[0])
        if T is None:
            raise ValueError("batch: missing key 'T_ref', expected it in the batch dict")
        T = np.asarray(T) if mesh is None else T
        if tuple(T.shape) != (B, 4, 4):
            raise ValueError(f"T_ref: got shape {tuple(T.shape)}, expected {(B, 4, 4)}")
        if mesh is None:
            b["T_ref"] = check_rigid_pose(T, "T_ref")
        else:
            b["T_ref"] = _sh.from_local(check_rigid_pose(_sh.local_data(T), "T_ref"), mesh, B)
        nb = int(ref_cache["depth"].shape[0])
        if nb not in (1, B):
            raise ValueError(f"ref_cache: got batch {nb}, expected 1 or {B} (the query batch)")
    pair_keys = b["pair_keys"] is not None
    key = b["pair_keys"] if pair_keys else program_key(b["key"])
    B = int(b["query_rgb"].shape[0])
    program, thresholds = _pose_program(config)
    thresholds = _pose_values(thresholds, params, config)
    sharding = None
    if mesh is not None:
        # data parallel: parameters, key and thresholds on every device, each stage's
        # outputs kept sharded like the batch
        sharding = _sh.data_sharding(mesh)
        params = None if params is None else _sh.replicate(params, mesh)
    q_in = (b["query_rgb"], b["query_mask"], b["K_query"], b.get("query_depth"))
    # the reference is always encoded by the same compiled program as the query, so a cached
    # reference gives bit-identical results to an uncached one
    q = _encode(params, *q_in, config, sharding)
    r = ref_cache if ref_cache is not None else _encode(
        params, b["ref_rgb"], b["ref_mask"], b["K_ref"], b.get("ref_depth"), config, sharding)
    # a batch-1 cache is broadcast here, outside the jit: the programs are those of an
    # uncached batch, and a cached reference gives the same bits as an uncached one
    r = _broadcast_ref(r, B) if mesh is None else _sharded_ref(r, B, mesh)
    if config.matcher == "loftr":
        m = _match_jit(params["matcher"], q["features"], r["features"], q["mask"], r["mask"],
                       config.loftr, sharding)
    else:
        m = _sift_host(q, r, config, mesh)
    q, r = _pose_inputs(q), _pose_inputs(r)
    if mesh is None:
        return _pose_jit(key, m, q, r, b["T_ref"], thresholds, program, None, pair_keys)
    return _pose_jit(_sh.replicate(key, mesh), m, q, r, b["T_ref"],
                     _sh.replicate(thresholds, mesh), program, sharding, pair_keys)


def _one_program_per_process(mesh) -> bool:
    """Whether the devices of this process run their rows of a batch sharded on ``mesh``
    one after another through the one-device programs (on its first device of the mesh)
    instead of as one SPMD program (``shard_map``): on CPU meshes. CPU devices of one process
    share its cores and its one intra-op thread pool, and jaxlib's batched LAPACK kernels
    (the SVDs of the Procrustes fits, the solves of the refinement) wait on that pool for
    their own work: devices that run them at the same time can take every thread and wait
    forever (jaxlib 0.10); running them side by side buys no speed (the same cores); and the
    one-device programs give every pair the bits of a one-device run, which the SPMD
    program of the same rows does not on CPU (it differs in the last bits, and RANSAC can
    amplify that). Processes still run side by side."""
    return _local_devices(mesh)[0].platform == "cpu"


def _local_devices(mesh) -> list:
    return [d for d in mesh.devices.flat if d.process_index == jax.process_index()]


def _to_device(tree, dev):
    """Array leaves of ``tree`` on ``dev`` alone (a replicated array gives its copy there;
    host data and other placements are copied)."""
    def put(x):
        if isinstance(x, jax.Array):
            if x.devices() == {dev}:
                return x
            if x.sharding.is_fully_replicated and dev in x.devices():
                return next(sh.data for sh in x.addressable_shards if sh.device == dev)
            if not x.is_fully_addressable:
                raise ValueError("params: got arrays sharded over processes, expected "
                                 "replicated or host parameters")
        return jax.device_put(np.asarray(x), dev)
    return jax.tree_util.tree_map(put, tree)


def _rows_of(tree, mesh, dev):
    """This process's rows of every batch-first leaf of a tree sharded on ``mesh``, on
    ``dev``; leaves not sharded on ``mesh`` (a batch-1 reference cache) are kept."""
    sh = _sh.data_sharding(mesh)
    return jax.tree_util.tree_map(
        lambda a: jax.device_put(_sh.local_data(a), dev)
        if isinstance(a, jax.Array) and a.sharding == sh else a, tree)


def _batch_pair_keys(batch: Mapping, B: int):
    """``batch['pair_keys']`` of a whole (sharded) batch of ``B`` pairs, checked
    (:func:`singref6d_jax.batch.check_pair_keys`; raw keys on the host), or ``None``; with
    ``batch['key']`` too it is an error."""
    pk = batch.get("pair_keys")
    if pk is None:
        return None
    if batch.get("key") is not None:
        raise ValueError("batch['pair_keys']: got it with batch['key'], expected one of the "
                         "two (pair_keys gives each pair its own key)")
    if not jax.dtypes.issubdtype(getattr(pk, "dtype", np.uint32), jax.dtypes.prng_key):
        pk = _sh.to_host(pk)
    return check_pair_keys(pk, B)


def _local_keys(batch: Mapping, B: int, rows: list):
    """The per-pair keys of this process's rows: ``batch['pair_keys']``'s rows, or the rows
    of ``split(key, B)`` (the keys the one-device program gives the pairs)."""
    pk = _batch_pair_keys(batch, B)
    if pk is None:
        pk = jax.random.split(program_key(check_key(batch.get("key"))), B)
    if jax.dtypes.issubdtype(pk.dtype, jax.dtypes.prng_key):
        return jax.random.wrap_key_data(np.asarray(jax.random.key_data(pk))[rows],
                                        impl=jax.random.key_impl(pk))
    return np.asarray(pk)[rows]


def _per_process(run, batch: Mapping, mesh, params, ref_cache=None):
    """``run(params, rows, ref_cache)`` (the one-device pipeline) on the rows of each of this
    process's devices of ``mesh`` in turn, under its first device of the mesh (one compiled
    program for all of them); every output leaf goes back sharded like the batch
    (:func:`_one_program_per_process`)."""
    arrays = {k: v for k, v in batch.items() if v is not None and k not in ("key", "pair_keys")}
    first = "query_rgb" if "query_rgb" in arrays else "ref_rgb"
    if first not in arrays:
        raise ValueError(f"batch: missing key {first!r}, expected it in the batch dict")
    B = int(arrays[first].shape[0])
    rows = _sh.local_rows(mesh, B)
    devs = _local_devices(mesh)
    local = {k: _sh.local_data(v) for k, v in arrays.items()}
    if "query_rgb" in arrays:
        local["pair_keys"] = _local_keys(batch, B, rows)
    n = len(rows) // len(devs)                 # rows per device (contiguous, in mesh order)
    params = None if params is None else _to_device(params, devs[0])
    cache = None if ref_cache is None else _rows_of(ref_cache, mesh, devs[0])

    def part(tree, i):
        return jax.tree_util.tree_map(
            lambda a: a[i * n:(i + 1) * n] if a.shape[0] == len(rows) else a, tree)
    outs = []
    with jax.default_device(devs[0]):
        for i in range(len(devs)):
            outs.append(jax.device_get(run(params, part(local, i),
                                           None if cache is None else part(cache, i))))
    return jax.tree_util.tree_map(
        lambda *a: _sh.from_local(np.concatenate(a), mesh, B), *outs)
