"""Synthetic rigid-registration problems for the pose solver (tests and ``bench_pose.py``)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = ["rigid_problem", "pair_batch", "angle_deg", "match_reprojection_error"]


def rigid_problem(seed: int, n: int = 2000, outlier_frac: float = 0.5, noise: float = 0.002):
    """``n`` 3D-3D correspondences of an object ~0.6 m in front of the camera.

    ``src`` are uniform in a 0.2 m cube centred at ``z = 0.6`` m; inliers are ``dst = R src +
    t`` plus isotropic Gaussian noise of ``noise`` metres; a random ``outlier_frac`` share of
    ``dst`` is replaced by uniform points in a 0.2 m cube around ``t + (0, 0, 0.6)``.

    Returns ``(src [n, 3] float32, dst [n, 3] float32, R [3, 3] float64, t [3] float64 (m),
    inlier mask [n] bool)``; deterministic in ``seed``."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    t = rng.normal(size=3) * 0.2
    src = rng.uniform(-0.1, 0.1, (n, 3)) + [0, 0, 0.6]
    dst = src @ R.T + t + rng.normal(0, noise, (n, 3))
    out = rng.random(n) < outlier_frac
    dst[out] = rng.uniform(-0.1, 0.1, (out.sum(), 3)) + t + [0, 0, 0.6]
    return src.astype(np.float32), dst.astype(np.float32), R, t, ~out


def pair_batch(pairs, depth: bool = True, key=None) -> dict:
    """The ``infer`` batch dict of a list of :func:`singref6d_jax.data.synthetic.make_pair`
    pairs: stacked RGB, masks, intrinsics, ``T_ref`` (+ the renderer's exact depth when
    ``depth``), and ``key`` (default ``jax.random.PRNGKey(0)``)."""
    import jax

    b = {"query_rgb": np.stack([p.query.rgb for p in pairs]),
         "ref_rgb": np.stack([p.ref.rgb for p in pairs]),
         "query_mask": np.stack([p.query.mask for p in pairs]),
         "ref_mask": np.stack([p.ref.mask for p in pairs]),
         "K_query": np.stack([p.query.K for p in pairs]),
         "K_ref": np.stack([p.ref.K for p in pairs]),
         "T_ref": np.stack([p.ref.T_m2c for p in pairs]),
         "key": jax.random.PRNGKey(0) if key is None else key}
    if depth:
        b["query_depth"] = np.stack([p.query.depth for p in pairs])
        b["ref_depth"] = np.stack([p.ref.depth for p in pairs])
    return b


def angle_deg(A, B):
    """Geodesic angle (degrees, float64) between rotations ``[..., 3, 3]`` (or the rotation
    blocks of ``[..., 4, 4]`` poses), in NumPy, as ``geometry.rotation_error`` computes it:
    ``atan2(|skew|, trace - 1)`` of ``A^T B`` (the tests' own arithmetic: eager jax.numpy would
    compile a program per shape)."""
    A = np.asarray(A, np.float64)[..., :3, :3]
    B = np.asarray(B, np.float64)[..., :3, :3]
    M = np.einsum("...ji,...jk->...ik", A, B)
    w = np.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0],
                  M[..., 1, 0] - M[..., 0, 1]], -1)
    return np.rad2deg(np.arctan2(np.linalg.norm(w, axis=-1), np.trace(M, 0, -2, -1) - 1.0))


def match_reprojection_error(pair, k0, k1):
    """Pixels between each matched reference keypoint ``k1 [n, 2]`` and where the ground
    truth puts its query keypoint ``k0 [n, 2]``: back-projected with the query's exact depth,
    moved by ``pair.T_q2r`` and projected with the (shared) intrinsics. ``pair``: a
    :func:`singref6d_jax.data.synthetic.make_pair` scene."""
    q = pair.query
    z = q.depth[np.round(k0[:, 1]).astype(int), np.round(k0[:, 0]).astype(int)]
    K = q.K.astype(np.float64)
    p = np.stack([(k0[:, 0] - K[0, 2]) / K[0, 0] * z, (k0[:, 1] - K[1, 2]) / K[1, 1] * z, z], -1)
    pr = p @ pair.T_q2r[:3, :3].T + pair.T_q2r[:3, 3]
    uv = pr[:, :2] / pr[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    return np.linalg.norm(uv - k1, axis=-1)
