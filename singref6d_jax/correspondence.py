"""From 2-D matches to a query pose: depth lookup, back-projection, RANSAC, composition.

Plain ``jnp`` (jit-able, batched with ``vmap`` over leading axes); shared by the demo, the
full :func:`singref6d_jax.infer` pipeline and the evaluation scripts.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp

from singref6d_jax.geometry import backproject_points, compose_query_pose
from singref6d_jax.matching.padded import Matches
from singref6d_jax.pose import (PoseResult, RansacConfig, depth_aware_threshold, ransac,
                                refine_similarity)
from singref6d_jax.roi import sample_nearest
from singref6d_jax import status as st
from singref6d_jax.verify import VerifyConfig, View, make_verifier

__all__ = ["sample_depth", "matches_to_points", "pose_from_matches", "QueryPose"]


def sample_depth(depth: jax.Array, uv: jax.Array) -> jax.Array:
    """Nearest-pixel depth at ``uv`` (``[N, 2]`` (u, v)) from ``depth`` ``[H, W]``; 0 outside
    the image. Nearest (not bilinear) so that points at silhouettes never mix object and
    background depth."""
    return sample_nearest(depth, uv[..., 0], uv[..., 1])


def matches_to_points(m: Matches, depth0, depth1, K0, K1):
    """Back-project both sides of (unbatched) matches.

    Returns ``(p0 [N,3], p1 [N,3], valid [N])``: camera-frame points of the query (image 0)
    and reference (image 1) keypoints; a match is valid only if both depths are finite and
    > 0.
    """
    z0 = sample_depth(depth0, m.kpts0)
    z1 = sample_depth(depth1, m.kpts1)
    ok = m.valid & (z0 > 0) & (z1 > 0) & jnp.isfinite(z0) & jnp.isfinite(z1)
    z0 = jnp.where(ok, z0, 0.0)
    z1 = jnp.where(ok, z1, 0.0)
    return backproject_points(m.kpts0, z0, K0), backproject_points(m.kpts1, z1, K1), ok


class QueryPose(NamedTuple):
    """T_query ``[..., 4, 4]`` (object->query camera), T_q2r ``[..., 4, 4]``, the RANSAC
    result, the 3-D correspondences used (``p_query``, ``p_ref`` ``[..., N, 3]``,
    ``point_valid`` ``[..., N]``) and ``scale`` ``[...]``: the relative scale of the query's
    depth to the reference's (``T_q2r`` maps ``scale * p_query`` onto ``p_ref``; 1 unless a
    depth error is modelled and the similarity refinement ran)."""
    T_query: jax.Array
    T_q2r: jax.Array
    solve: PoseResult
    p_query: jax.Array
    p_ref: jax.Array
    point_valid: jax.Array
    scale: jax.Array


def pose_from_matches(key, m: Matches, depth_q, depth_r, K_q, K_r, T_ref,
                      cfg: RansacConfig = RansacConfig(), *, mask_q=None, mask_r=None,
                      gray_q=None, gray_r=None, verify: Optional[VerifyConfig] = None,
                      verify_thresholds: Optional[dict] = None,
                      depth_error: float = 0.0, register=None,
                      register_hypotheses: int = 4) -> QueryPose:
    """Solve the query pose of one pair (``vmap`` for batches).

    Args:
      key: PRNG key. m: matches (kpts0 = query, kpts1 = reference), ``N`` slots.
      depth_q, depth_r: ``[Hq, Wq]``, ``[Hr, Wr]`` metric depth (m, 0 invalid).
      K_q, K_r: ``[3, 3]``. T_ref: ``[4, 4]`` reference object->camera pose.
      mask_q, mask_r: ``[Hq, Wq]``, ``[Hr, Wr]`` object masks (needed with ``verify``).
      gray_q, gray_r: optional gray images of the same sizes (the photometric check).
      verify: :class:`~singref6d_jax.verify.VerifyConfig` to check the hypotheses densely
        against both views' depth and masks (:mod:`singref6d_jax.verify`), or None.
      verify_thresholds: optional acceptance thresholds of ``verify`` as float32 scalars
        (:func:`singref6d_jax.verify.split_thresholds`): values, not part of the program.
      depth_error: the relative error of both views' depth (0 = exact, the default). With
        ``e > 0`` (predicted depth) the RANSAC inlier threshold and the dense check's depth
        tolerance grow with ``e`` times the depth, and a valid pose is refined as a bounded
        similarity (:func:`~singref6d_jax.pose.refine_similarity`: relative scale within
        ``1 ± cfg.max_scale``; 3-D residuals weighted by the depth's error, with the
        matches' reprojection and epipolar residuals beside them) on the matches within
        three inlier thresholds of it; a refinement that turns it by more than 10 degrees is
        dropped. The reference pose anchors the scale: the query's depth is rescaled to the
        reference's, so ``T_query`` is in the reference's metric.
      register: a learned registration in place of RANSAC (PointDSC: ``register(src [N, 3],
        dst [N, 3], valid [N]) -> dict`` with ``T``, ``T_raw``, ``inliers``,
        ``num_inliers``, ``valid``, ``status``, ``confidence``, ``seed_trans [S, 4, 4]``,
        ``fitness [S]`` as :func:`singref6d_jax.models.pointdsc.apply` returns per pair).
        Without ``verify`` its pose is the answer; with ``verify`` its refined pose and its
        ``register_hypotheses - 1`` fittest seeds' poses join RANSAC's candidates in the
        dense check (:func:`~singref6d_jax.pose.ransac` ``extra_hypotheses``).
    Returns:
      :class:`QueryPose`; where the solve is invalid ``T_q2r`` is identity, ``scale`` 1 and
      ``T_query = T_ref`` (a finite placeholder; check ``solve.valid`` / ``solve.status``).
      ``solve.status`` distinguishes ``too_few_matches`` (fewer than 3 valid matches) from
      ``no_depth_at_matches`` (matches, but fewer than 3 with depth on both sides).
    """
    p_q, p_r, ok = matches_to_points(m, depth_q, depth_r, K_q, K_r)
    verifier = None
    if verify is not None:
        if mask_q is None or mask_r is None:
            raise ValueError("mask_q / mask_r: got None, expected the object masks for "
                             "dense verification")
        verifier = make_verifier(jax.random.fold_in(key, 1), View(depth_q, mask_q, K_q, gray_q),
                                 View(depth_r, mask_r, K_r, gray_r), verify,
                                 thresholds=verify_thresholds, depth_error=depth_error)
    weight = jnp.where(ok, jnp.maximum(m.score, 1e-3), 0.0)
    threshold = None
    if depth_error:
        z = jnp.where(ok, p_q[:, 2], jnp.nan)
        z = jnp.where(jnp.any(ok), jnp.nanmedian(z), 0.0)
        threshold = depth_aware_threshold(cfg.inlier_threshold, depth_error,
                                          cfg.depth_error_gain, z)
    if register is None:
        res = ransac(key, p_q, p_r, ok, weight, cfg, verify=verifier, inlier_threshold=threshold)
    else:
        d = register(p_q, p_r, ok)
        if verifier is None:
            res = PoseResult(d["T"], d["inliers"], d["num_inliers"], d["valid"], d["status"],
                             d["confidence"])
        else:
            fit, top = jax.lax.top_k(d["fitness"], max(0, min(register_hypotheses - 1,
                                                              d["fitness"].shape[0])))
            Tx = jnp.concatenate([d["T_raw"][None], d["seed_trans"][top]], 0)
            enough = d["status"] != st.TOO_FEW_MATCHES
            okx = jnp.concatenate([enough[None], enough & (fit >= 0)])
            okx = okx & jnp.all(jnp.isfinite(Tx), (-2, -1))
            res = ransac(key, p_q, p_r, ok, weight, cfg, verify=verifier,
                         inlier_threshold=threshold, extra_hypotheses=(Tx, okx))
    n_m = jnp.sum(m.valid)
    # too few because the depth is missing at the matches, not because they are few (a
    # learned registration may need more than 3 points: its own too_few_matches stands)
    no_depth = (res.status == st.TOO_FEW_MATCHES) & (n_m >= 3) & (jnp.sum(ok) < 3)
    res = res._replace(status=jnp.where(no_depth, st.NO_DEPTH_AT_MATCHES, res.status))
    T, scale = res.T, jnp.float32(1.0)
    if depth_error and cfg.max_scale > 0:
        # the matches near the verified pose (3 inlier thresholds: its rotation may be a few
        # degrees off where the depth's distortion tilted the surfaces); the refinement's
        # robust weights sort them
        r2 = jnp.sum((p_q @ res.T[:3, :3].T + res.T[:3, 3] - p_r) ** 2, -1)
        near = ok & (r2 < jnp.square(3.0 * threshold))
        Ts, s, fit = refine_similarity(res.T, p_q, p_r, jnp.where(near, weight, 0.0),
                                       m.kpts0, m.kpts1, K_q, K_r, depth_error=depth_error,
                                       max_scale=cfg.max_scale, pixel_sigma=cfg.pixel_sigma,
                                       epipolar_sigma=cfg.epipolar_sigma)
        # a refinement that turned the verified pose by more than 10 degrees left its basin
        c = (jnp.trace(Ts[:3, :3].T @ res.T[:3, :3]) - 1.0) * 0.5
        use = res.valid & fit & (c > jnp.cos(jnp.deg2rad(10.0)))
        T = jnp.where(use, Ts, res.T)
        scale = jnp.where(use, s, 1.0).astype(jnp.float32)
        res = res._replace(T=T)
    T_query = compose_query_pose(T, T_ref)
    return QueryPose(T_query, T, res, p_q, p_r, ok, scale)
