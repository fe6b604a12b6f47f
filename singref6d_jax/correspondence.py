"""From 2-D matches to a query pose: depth lookup, back-projection, RANSAC, composition.

Plain ``jnp`` (jit-able, batched with ``vmap`` over leading axes); shared by the demo, the
full :func:`singref6d_jax.infer` pipeline and the evaluation scripts.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from singref6d_jax.geometry import backproject_points, compose_query_pose
from singref6d_jax.matching.padded import Matches
from singref6d_jax.pose import PoseResult, RansacConfig, ransac

__all__ = ["sample_depth", "matches_to_points", "pose_from_matches", "QueryPose"]


def sample_depth(depth: jax.Array, uv: jax.Array) -> jax.Array:
    """Nearest-pixel depth at ``uv`` (``[N, 2]`` (u, v)) from ``depth`` ``[H, W]``; 0 outside
    the image. Nearest (not bilinear) so that points at silhouettes never mix object and
    background depth."""
    H, W = depth.shape
    col = jnp.round(uv[..., 0]).astype(jnp.int32)
    row = jnp.round(uv[..., 1]).astype(jnp.int32)
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    z = depth[jnp.clip(row, 0, H - 1), jnp.clip(col, 0, W - 1)]
    return jnp.where(inside, z, 0.0)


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
    result and the 3-D correspondences used (``p_query``, ``p_ref`` ``[..., N, 3]``,
    ``point_valid`` ``[..., N]``)."""
    T_query: jax.Array
    T_q2r: jax.Array
    solve: PoseResult
    p_query: jax.Array
    p_ref: jax.Array
    point_valid: jax.Array


def pose_from_matches(key, m: Matches, depth_q, depth_r, K_q, K_r, T_ref,
                      cfg: RansacConfig = RansacConfig()) -> QueryPose:
    """Solve the query pose of one pair (``vmap`` for batches).

    Args:
      key: PRNG key. m: matches (kpts0 = query, kpts1 = reference), ``N`` slots.
      depth_q, depth_r: ``[Hq, Wq]``, ``[Hr, Wr]`` metric depth (m, 0 invalid).
      K_q, K_r: ``[3, 3]``. T_ref: ``[4, 4]`` reference object->camera pose.
    Returns:
      :class:`QueryPose`; where the solve is invalid ``T_q2r`` is identity and
      ``T_query = T_ref`` (a finite placeholder; check ``solve.valid``).
    """
    p_q, p_r, ok = matches_to_points(m, depth_q, depth_r, K_q, K_r)
    res = ransac(key, p_q, p_r, ok, jnp.where(ok, jnp.maximum(m.score, 1e-3), 0.0), cfg)
    T_query = compose_query_pose(res.T, T_ref)
    return QueryPose(T_query, res.T, res, p_q, p_r, ok)
