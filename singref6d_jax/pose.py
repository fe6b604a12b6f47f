"""Rigid registration from 3-D–3-D correspondences (plain ``jnp``, jit-able, no Flax).

* :func:`weighted_procrustes` — weighted Kabsch/Umeyama (rotation + translation, no scale),
  batched, reflection-safe, zero-weight safe.
* :func:`spectral_filter` — training-free spatial-consistency scores (pairwise length
  compatibility + leading eigenvector, in the spirit of PointDSC / SC²-PCR). The paper uses
  a learned PointDSC; this needs no weights.
* :func:`ransac` — a fixed number of 3-point hypotheses evaluated with ``vmap`` in one
  ``jit``, samples drawn only among valid entries of a padded correspondence set, a metric
  inlier threshold, then iteratively-reweighted least-squares refinement on the inliers.

Correspondences are padded to a static size ``N`` with a boolean ``valid`` mask. The
transform solved for maps ``src`` onto ``dst``: ``dst ≈ R @ src + t`` (for SingRef6D:
``src`` = query-camera points, ``dst`` = reference-camera points, ``T = T_q2r``).
Failure is a value: ``valid=False`` with an identity pose, never NaN.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from singref6d_jax import status as st
from singref6d_jax.geometry import se3, so3_exp

__all__ = ["RansacConfig", "PoseResult", "weighted_procrustes", "spectral_filter", "ransac",
           "solve_pose", "check_correspondences", "span_ratio", "Verifier",
           "depth_aware_threshold", "refine_similarity"]


@dataclass(frozen=True)
class RansacConfig:
    """Static RANSAC settings (hashable: pass as a static argument).

    Hypotheses and refinement:
      num_hypotheses: number of 3-point hypotheses, all evaluated in parallel.
      inlier_threshold: residual (metres) below which a correspondence is an inlier.
      refine_iters: IRLS iterations on the inliers of the best hypothesis (0 = none).
      prefilter: ``None`` or ``"spectral"`` (see :func:`spectral_filter`).
      spectral_sigma: length-difference scale (metres) of the compatibility kernel.
      spectral_keep: keep correspondences whose spectral score >= this fraction of the max.
      min_sample_area: a 3-point sample whose triangle area (m²) is below this, in either
        point set, is degenerate and gets no vote.
      top_k: with a dense verifier (:func:`ransac` ``verify=``), every hypothesis is scored
        densely and this many of the best are refined and scored again; the verifier picks
        the winner.

    Depth that errs (used only with a stated relative depth error ``e > 0``, e.g.
    ``PipelineConfig.depth_error`` for predicted depth; exact depth, ``e = 0``, runs none of
    it):
      depth_error_gain: the inlier threshold becomes ``sqrt(inlier_threshold² +
        (depth_error_gain * e * z)²)`` with ``z`` the median depth of the query points
        (:func:`depth_aware_threshold`).
      max_scale: the verified pose is refined as a bounded similarity (relative scale within
        ``1 ± max_scale``, :func:`refine_similarity`) on its inliers, 3-D residuals weighted
        by the depth's error and the matches' reprojections (pixels) beside them;
        0 turns the refinement off.
      pixel_sigma: the matches' pixel error (crop pixels) of the reprojection residuals in
        that refinement.
      epipolar_sigma: the same for its epipolar (Sampson) residuals, which read no depth at
        all (``None``: none).

    Acceptance (a pose is ``valid`` only if all hold; the defaults were chosen from the
    false-valid / false-invalid counts on the synthetic evaluation sets, see
    ``benchmarks/RESULTS.md``):
      min_inliers: at least this many inliers (absolute count).
      min_inlier_fraction: at least this fraction of the valid correspondences are inliers.
      min_span: the inliers span the object: the square root of the second-largest
        eigenvalue of their covariance (their extent across the dominant direction) is at
        least this fraction of the square root of the largest eigenvalue of all valid
        ``src`` points' covariance (the object's extent, as seen by the matches). Rejects
        inliers on a line or on a small patch, which leave a rotation (nearly) unobservable.
    """
    num_hypotheses: int = 1024
    inlier_threshold: float = 0.01
    refine_iters: int = 5
    min_inliers: int = 3
    min_inlier_fraction: float = 0.15
    min_span: float = 0.05
    prefilter: str | None = None
    spectral_sigma: float = 0.01
    spectral_keep: float = 0.1
    min_sample_area: float = 1e-8
    top_k: int = 16
    depth_error_gain: float = 0.5
    max_scale: float = 0.15
    pixel_sigma: float = 3.0
    epipolar_sigma: Optional[float] = 0.5

    def __post_init__(self):
        if self.num_hypotheses < 1:
            raise ValueError(f"num_hypotheses: got {self.num_hypotheses}, expected >= 1")
        if not self.inlier_threshold > 0:
            raise ValueError(f"inlier_threshold: got {self.inlier_threshold}, expected > 0 m")
        if self.prefilter not in (None, "spectral"):
            raise ValueError(f"prefilter: got {self.prefilter!r}, expected None or 'spectral'")
        if self.min_inliers < 3:
            raise ValueError(f"min_inliers: got {self.min_inliers}, expected >= 3")
        if not 0.0 <= self.min_inlier_fraction <= 1.0:
            raise ValueError(f"min_inlier_fraction: got {self.min_inlier_fraction}, "
                             "expected a fraction in [0, 1]")
        if not 0.0 <= self.min_span <= 1.0:
            raise ValueError(f"min_span: got {self.min_span}, expected a fraction in [0, 1]")
        if self.top_k < 1:
            raise ValueError(f"top_k: got {self.top_k}, expected >= 1")
        if not self.depth_error_gain >= 0:
            raise ValueError(f"depth_error_gain: got {self.depth_error_gain}, expected >= 0")
        if not 0.0 <= self.max_scale < 1.0:
            raise ValueError(f"max_scale: got {self.max_scale}, expected a fraction in [0, 1) "
                             "(0 = no similarity refinement)")
        if not self.pixel_sigma > 0:
            raise ValueError(f"pixel_sigma: got {self.pixel_sigma}, expected > 0 pixels")
        if self.epipolar_sigma is not None and not self.epipolar_sigma > 0:
            raise ValueError(f"epipolar_sigma: got {self.epipolar_sigma}, expected > 0 pixels "
                             "or None")


class PoseResult(NamedTuple):
    """Output of :func:`ransac` (leading batch dims ``...`` as the input).

    T: ``[..., 4, 4]`` src->dst transform (identity where ``valid`` is False).
    inliers: ``[..., N]`` bool inlier mask under the final ``T`` (all False if invalid).
    num_inliers: ``[...]`` int32. valid: ``[...]`` bool.
    status: ``[...]`` int32 :mod:`singref6d_jax.status` code (``OK`` iff valid).
    confidence: ``[...]`` float32 in [0, 1]: the verifier's score of the pose when a
      verifier is given, else the inlier fraction; 0 where not valid.
    """
    T: jax.Array
    inliers: jax.Array
    num_inliers: jax.Array
    valid: jax.Array
    status: jax.Array
    confidence: jax.Array


def check_correspondences(src, dst, valid=None):
    """Host-side validation of ``src``/``dst`` ``[..., N, 3]`` and ``valid`` ``[..., N]``."""
    import numpy as np

    for name, a in (("src", src), ("dst", dst)):
        shape = np.shape(a)
        if len(shape) < 2 or shape[-1] != 3:
            raise ValueError(f"{name}: got shape {tuple(shape)}, expected [..., N, 3] points")
        dt = getattr(a, "dtype", np.asarray(a).dtype)
        if not jnp.issubdtype(dt, jnp.floating):
            raise ValueError(f"{name}: got dtype {dt}, expected floating point metres")
    if np.shape(src) != np.shape(dst):
        raise ValueError(f"dst: got shape {tuple(np.shape(dst))}, expected the shape of src "
                         f"{tuple(np.shape(src))}")
    if valid is not None and np.shape(valid) != np.shape(src)[:-1]:
        raise ValueError(f"valid: got shape {tuple(np.shape(valid))}, expected "
                         f"{tuple(np.shape(src)[:-1])}")


def weighted_procrustes(src: jax.Array, dst: jax.Array, w: jax.Array | None = None,
                        eps: float = 1e-12):
    """Weighted least-squares rigid transform ``argmin_{R,t} Σ w_i ||R src_i + t - dst_i||²``.

    Args:
      src, dst: ``[..., N, 3]`` points. w: ``[..., N]`` non-negative weights (default 1).
    Returns:
      ``(T, ok)``: ``[..., 4, 4]`` transform (identity where not ``ok``) and ``[...]`` bool,
      False when the total weight is ~0 or the result is non-finite. ``det(R) = +1`` always
      (reflections are corrected, Umeyama 1991).
    """
    src = jnp.asarray(src, jnp.float32)
    dst = jnp.asarray(dst, jnp.float32)
    if w is None:
        w = jnp.ones(src.shape[:-1], jnp.float32)
    w = jnp.maximum(jnp.asarray(w, jnp.float32), 0.0)
    wsum = jnp.sum(w, axis=-1, keepdims=True)
    ok = wsum[..., 0] > eps
    wn = w / jnp.where(wsum > eps, wsum, 1.0)
    mu_s = jnp.einsum("...n,...nd->...d", wn, src)
    mu_d = jnp.einsum("...n,...nd->...d", wn, dst)
    xs = src - mu_s[..., None, :]
    xd = dst - mu_d[..., None, :]
    H = jnp.einsum("...n,...ni,...nj->...ij", wn, xs, xd, precision="highest")  # Σ w s d^T
    U, _, Vh = jnp.linalg.svd(H)
    V = jnp.swapaxes(Vh, -1, -2)
    d = jnp.sign(jnp.linalg.det(jnp.matmul(V, jnp.swapaxes(U, -1, -2))))
    d = jnp.where(d == 0, 1.0, d)
    D = jnp.ones(H.shape[:-1], jnp.float32).at[..., 2].set(d)
    R = jnp.einsum("...ij,...j,...kj->...ik", V, D, U)
    t = mu_d - jnp.einsum("...ij,...j->...i", R, mu_s)
    T = se3(R, t)
    finite = jnp.all(jnp.isfinite(T), axis=(-2, -1))
    ok = ok & finite
    eye = jnp.broadcast_to(jnp.eye(4, dtype=jnp.float32), T.shape)
    return jnp.where(ok[..., None, None], T, eye), ok


def _residuals_sq(T: jax.Array, src: jax.Array, dst: jax.Array) -> jax.Array:
    """Squared residuals ``||R src + t - dst||²``: T ``[..., 4, 4]``, points ``[..., N, 3]``
    -> ``[..., N]``. Written as broadcast multiply-adds (one fused elementwise loop) rather
    than a batched matmul, which XLA:CPU lays out poorly for 3-vectors."""
    out = 0.0
    for i in range(3):
        p = (T[..., i, 0, None] * src[..., 0] + T[..., i, 1, None] * src[..., 1]
             + T[..., i, 2, None] * src[..., 2] + T[..., i, 3, None] - dst[..., i])
        out = out + p * p
    return out


def spectral_filter(src: jax.Array, dst: jax.Array, valid: jax.Array, *, sigma: float = 0.01,
                    iters: int = 30) -> jax.Array:
    """Spatial-consistency score of each correspondence (unbatched: ``vmap`` for batches).

    A rigid motion preserves distances, so correspondences ``i, j`` are compatible when
    ``|‖src_i − src_j‖ − ‖dst_i − dst_j‖|`` is small. The compatibility matrix
    ``M_ij = max(0, 1 − d_ij² / σ²)`` (zero on the diagonal and for invalid entries) has a
    leading eigenvector concentrated on the largest mutually consistent (inlier) cluster;
    it is found by power iteration.

    Args:
      src, dst: ``[N, 3]``; valid: ``[N]`` bool; sigma: metres.
    Returns:
      ``[N]`` float32 scores in ``[0, 1]`` (max-normalised; 0 for invalid entries).
    """
    src = jnp.asarray(src, jnp.float32)
    dst = jnp.asarray(dst, jnp.float32)
    v = jnp.asarray(valid, bool)

    def pdist(x):
        sq = jnp.sum(x * x, -1)
        d2 = sq[:, None] + sq[None, :] - 2.0 * jnp.matmul(x, x.T, precision="highest")
        return jnp.sqrt(jnp.maximum(d2, 0.0))

    diff = pdist(src) - pdist(dst)
    M = jnp.maximum(0.0, 1.0 - (diff * diff) / (sigma * sigma))
    vv = v[:, None] & v[None, :]
    M = jnp.where(vv, M, 0.0) * (1.0 - jnp.eye(src.shape[0], dtype=jnp.float32))

    x0 = v.astype(jnp.float32)

    def body(_, x):
        y = M @ x
        return y / jnp.maximum(jnp.linalg.norm(y), 1e-12)

    x = jax.lax.fori_loop(0, iters, body, x0 / jnp.maximum(jnp.linalg.norm(x0), 1e-12))
    x = jnp.where(v, jnp.abs(x), 0.0)
    return x / jnp.maximum(jnp.max(x), 1e-12)


def _sample_triplets(key: jax.Array, n_valid: jax.Array, num: int) -> jax.Array:
    """``[num, 3]`` distinct indices in ``[0, n_valid)`` (requires n_valid >= 3 to be
    meaningful; clamped otherwise)."""
    n = jnp.maximum(n_valid, 3)
    k0, k1, k2 = jax.random.split(key, 3)
    i0 = jax.random.randint(k0, (num,), 0, n)
    i1 = jax.random.randint(k1, (num,), 0, n - 1)
    i1 = i1 + (i1 >= i0)
    lo, hi = jnp.minimum(i0, i1), jnp.maximum(i0, i1)
    i2 = jax.random.randint(k2, (num,), 0, n - 2)
    i2 = i2 + (i2 >= lo)
    i2 = i2 + (i2 >= hi)
    return jnp.stack([i0, i1, i2], -1)


def _spread(p: jax.Array, mask: jax.Array) -> jax.Array:
    """Eigenvalues (ascending, ``[3]``) of the covariance of the masked points ``p [N, 3]``."""
    w = mask.astype(jnp.float32)
    n = jnp.maximum(jnp.sum(w), 1.0)
    mu = jnp.sum(p * w[:, None], 0) / n
    x = (p - mu) * w[:, None]
    return jnp.maximum(jnp.linalg.eigvalsh(jnp.matmul(x.T, x, precision="highest") / n), 0.0)


def span_ratio(p: jax.Array, inliers: jax.Array, valid: jax.Array) -> jax.Array:
    """How well the inliers span the object: ``sqrt(λ2(inliers) / λ3(valid))`` with ``λ2`` the
    second-largest eigenvalue of the inliers' covariance and ``λ3`` the largest of all valid
    points' covariance. ~0 for inliers on a line or a small patch; about 0.3-1 for inliers
    spread over a compact object. Unbatched (``[N, 3]``, ``[N]``, ``[N]``)."""
    ev_in = _spread(p, inliers)
    ev_all = _spread(p, valid)
    return jnp.sqrt(ev_in[1] / jnp.maximum(ev_all[2], 1e-20))


class Verifier(NamedTuple):
    """A dense check of candidate poses, built by :func:`singref6d_jax.verify.make_verifier`
    (any object with these fields works; everything must be traceable).

    score: ``score(T [K, 4, 4], inlier_fraction [K]) -> (rank [K], confidence [K],
      accept [K] bool, strong [K] bool)``: rank orders candidates (higher is better),
      confidence in [0, 1], accept says whether the candidate passes the dense check on its
      own, strong whether it passes a stricter one that accepts a candidate with too little
      match support (used for ``hypotheses`` when matches are too few).
    refine: ``refine(T [K, 4, 4]) -> [r*K, 4, 4]`` (e.g. dense ICP; identity is fine): the
      candidates, possibly with refined copies appended as ``r - 1`` more blocks of ``K``.
    hypotheses: ``[G, 4, 4]`` extra candidate poses that need no matches (e.g. from the two
      object point clouds), or ``None``.
    perturb: optional ``perturb(T [n, 4, 4]) -> [m, 4, 4]``: a local search around the
      ``perturb_top`` best candidates (after the first ranking; e.g. small rotations, each
      re-aligned by ICP). Its poses join the pool and are scored like the others.
    perturb_top: how many of the best candidates ``perturb`` receives (0 = no local search).
    climb: optional ``climb(T [n, 4, 4]) -> [n, 4, 4]``: the last stage, on the
      ``climb_top`` best candidates of the whole pool (after the local search): each moved
      to a better-scoring pose nearby (e.g. a pattern search on the dense score). The
      climbed poses join the pool and are scored like the others.
    climb_top: how many of the best candidates ``climb`` receives (0 = none).
    climb_check: ``climb_check(T [n, 4, 4]) -> [n] bool``, required with ``climb``: whether
      a climbed pose passes, with or without match support (``accept`` must hold too;
      ``strong`` does not apply to it). A search that maximised the score lifts wrong poses
      too, so this should be a separate test (e.g. the dense score on a fresh sample).
    """
    score: Callable
    refine: Callable
    hypotheses: Optional[jax.Array]
    perturb: Optional[Callable] = None
    perturb_top: int = 0
    climb: Optional[Callable] = None
    climb_top: int = 0
    climb_check: Optional[Callable] = None


def _msac_hypotheses(key, src, dst, valid, valid_s, cfg: RansacConfig, th):
    """``num_hypotheses`` 3-point hypotheses among ``valid_s`` and their MSAC scores over
    ``valid``: ``(T [H, 4, 4], score [H])`` (``-inf`` for degenerate samples)."""
    n_valid = jnp.sum(valid_s).astype(jnp.int32)
    # Valid entries first (stable), so uniform indices in [0, n_valid) hit valid entries.
    order = jnp.argsort(~valid_s, stable=True)
    idx = order[_sample_triplets(key, n_valid, cfg.num_hypotheses)]       # [H, 3]
    s3, d3 = src[idx], dst[idx]                                             # [H, 3, 3]

    def well_shaped(p):
        # twice the triangle area vs. its squared edge lengths: ~0 for (near-)collinear or
        # coincident samples, scale-free, so float32 rounding on long thin triangles fails it
        e1, e2, e3 = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 2] - p[:, 1]
        a2 = jnp.linalg.norm(jnp.cross(e1, e2), axis=-1)
        l2 = jnp.sum(e1 * e1, -1) + jnp.sum(e2 * e2, -1) + jnp.sum(e3 * e3, -1)
        return (0.5 * a2 > cfg.min_sample_area) & (a2 > 1e-3 * l2)

    nondeg = well_shaped(s3) & well_shaped(d3)
    Th, ok = weighted_procrustes(s3, d3)                                    # [H, 4, 4]
    ok = ok & nondeg & (n_valid >= 3)
    r2 = _residuals_sq(Th, src[None], dst[None])                            # [H, N]
    # MSAC score (Torr & Zisserman 2000): each valid correspondence contributes
    # 1 - min(r²/th², 1), i.e. an inlier count that also prefers smaller inlier residuals.
    gain = jnp.where(valid[None], 1.0 - jnp.minimum(r2 * (1.0 / (th * th)), 1.0), 0.0)
    return Th, jnp.where(ok, jnp.sum(gain, -1), -jnp.inf)


def _irls(T, src, dst, valid, weight, cfg: RansacConfig, th):
    """Iteratively-reweighted least squares (Geman–McClure) on the inliers of ``T``
    (``th``: the inlier threshold, metres)."""

    def refine(_, T):
        r2 = _residuals_sq(T, src, dst)
        inl_w = valid & (r2 < th * th)
        w = inl_w * weight * (th * th / (th * th + r2)) ** 2
        Tn, okn = weighted_procrustes(src, dst, w)
        return jnp.where(okn & (jnp.sum(inl_w) >= 3), Tn, T)

    if cfg.refine_iters > 0:
        T = jax.lax.fori_loop(0, cfg.refine_iters, refine, T)
    return T


def _ransac_single(key, src, dst, valid, weight, cfg: RansacConfig,
                   verify: Optional[Verifier] = None, threshold=None, extra=None) -> PoseResult:
    valid = valid & jnp.all(jnp.isfinite(src), -1) & jnp.all(jnp.isfinite(dst), -1)
    src = jnp.where(valid[:, None], src, 0.0)
    dst = jnp.where(valid[:, None], dst, 0.0)
    if cfg.prefilter == "spectral":
        sc = spectral_filter(src, dst, valid, sigma=cfg.spectral_sigma)
        keep = valid & (sc >= cfg.spectral_keep)
        valid_s = jnp.where(jnp.sum(keep) >= 3, keep, valid)
    else:
        valid_s = valid
    n_valid = jnp.sum(valid).astype(jnp.int32)
    nv = jnp.maximum(n_valid, 1).astype(jnp.float32)
    th = cfg.inlier_threshold if threshold is None else threshold
    th2 = th * th
    Th, score = _msac_hypotheses(key, src, dst, valid, valid_s, cfg, th)

    def supported(num):
        return (num >= cfg.min_inliers) & (num >= cfg.min_inlier_fraction * n_valid)

    if verify is None:
        best = jnp.argmax(score)
        T = _irls(Th[best], src, dst, valid, weight, cfg, th)
        inliers = valid & (_residuals_sq(T, src, dst) < th2)
        num = jnp.sum(inliers).astype(jnp.int32)
        support = supported(num) & jnp.isfinite(score[best])
        spans = span_ratio(src, inliers, valid) >= cfg.min_span
        dense_ok, strong = jnp.array(True), jnp.array(False)
        conf = num / nv
    else:
        # every hypothesis is checked densely (as cheap as its MSAC score), so a wrong
        # consensus of matches cannot crowd the right hypothesis out of the top k
        k = min(cfg.top_k, cfg.num_hypotheses)
        real = jnp.isfinite(score)
        rank0 = verify.score(Th, jnp.where(real, score, 0.0) / nv)[0]
        top_s, top_i = jax.lax.top_k(jnp.where(real, rank0, -jnp.inf), k)
        Tk = jax.vmap(lambda T: _irls(T, src, dst, valid, weight, cfg, th))(Th[top_i])
        cand_ok = jnp.isfinite(top_s)             # a real (non-degenerate) hypothesis
        if verify.hypotheses is not None:
            G = verify.hypotheses.shape[0]
            Tk = jnp.concatenate([Tk, verify.hypotheses.astype(jnp.float32)], 0)
            cand_ok = jnp.concatenate([cand_ok, jnp.ones((G,), bool)])
        if extra is not None:                     # another solver's poses (e.g. PointDSC)
            Tk = jnp.concatenate([Tk, extra[0].astype(jnp.float32)], 0)
            cand_ok = jnp.concatenate([cand_ok, jnp.asarray(extra[1], bool)])
        Tr = verify.refine(Tk)                    # [K', 4, 4], K' a multiple of K
        Tk, cand_ok = Tr, jnp.tile(cand_ok, Tr.shape[0] // Tk.shape[0])

        def evaluate(Tk, cand_ok, climbed=False):
            cand_ok = cand_ok & jnp.all(jnp.isfinite(Tk), (-2, -1))
            inl_k = valid[None] & (_residuals_sq(Tk, src[None], dst[None]) < th2)   # [K, N]
            num_k = jnp.sum(inl_k, -1).astype(jnp.int32)
            rank, conf_k, acc_k, strong_k = verify.score(Tk, num_k / nv)
            support_k = supported(num_k)
            spans_k = jax.vmap(lambda i: span_ratio(src, i, valid))(inl_k) >= cfg.min_span
            if climbed:                   # a search that maximised the score: stricter
                acc_k = strong_k = acc_k & verify.climb_check(Tk)
            else:
                strong_k = strong_k & acc_k
            # candidates that pass every acceptance test rank above all others
            passes = acc_k & ((support_k & spans_k) | strong_k)
            order = jnp.where(cand_ok, rank + 4.0 * passes, -jnp.inf)
            return (Tk, cand_ok, inl_k, num_k, order, conf_k, acc_k, support_k, spans_k,
                    strong_k)

        pool = evaluate(Tk, cand_ok)
        if verify.perturb is not None and verify.perturb_top > 0:
            # local search around the best candidates: its poses join the pool
            n_top = min(verify.perturb_top, pool[0].shape[0])
            top_o, top_i = jax.lax.top_k(pool[4], n_top)
            Tp = verify.perturb(pool[0][top_i])
            reps = Tp.shape[0] // n_top
            more = evaluate(Tp, jnp.repeat(jnp.isfinite(top_o), reps))
            pool = tuple(jnp.concatenate([a, b], 0) for a, b in zip(pool, more))
        if verify.climb is not None and verify.climb_top > 0:
            if verify.climb_check is None:
                raise ValueError("verify.climb_check: got None, expected a callable "
                                 "(T [n, 4, 4]) -> [n] bool that accepts climbed poses")
            n_top = min(verify.climb_top, pool[0].shape[0])
            top_o, top_i = jax.lax.top_k(pool[4], n_top)
            more = evaluate(verify.climb(pool[0][top_i]), jnp.isfinite(top_o), climbed=True)
            pool = tuple(jnp.concatenate([a, b], 0) for a, b in zip(pool, more))
        Tk, cand_ok, inl_k, num_k, order, conf_k, acc_k, support_k, spans_k, strong_k = pool
        best = jnp.argmax(order)
        T, inliers, num = Tk[best], inl_k[best], num_k[best]
        support, spans = support_k[best] & cand_ok[best], spans_k[best]
        dense_ok, strong = acc_k[best], strong_k[best] & cand_ok[best]
        conf = conf_k[best]

    finite = jnp.all(jnp.isfinite(T))
    matched_ok = support & spans
    is_valid = finite & dense_ok & (matched_ok | strong)
    # the first reason that applies, most fundamental first
    status = jnp.where(support & ~spans & ~strong, st.DEGENERATE_INLIERS,
                       st.REJECTED_BY_VERIFICATION)
    status = jnp.where(~finite | ~(support | strong), st.NO_CONSENSUS, status)
    status = jnp.where((n_valid < 3) & ~strong, st.TOO_FEW_MATCHES, status)
    status = jnp.where(is_valid, st.OK, status).astype(jnp.int32)
    T = jnp.where(is_valid, T, jnp.eye(4, dtype=jnp.float32))
    inliers = inliers & is_valid
    conf = jnp.where(is_valid, jnp.clip(conf, 0.0, 1.0), 0.0).astype(jnp.float32)
    return PoseResult(T, inliers, jnp.where(is_valid, num, 0), is_valid, status, conf)


def ransac(key: jax.Array, src: jax.Array, dst: jax.Array, valid: jax.Array | None = None,
           weight: jax.Array | None = None, cfg: RansacConfig = RansacConfig(),
           verify: Optional[Verifier] = None, inlier_threshold=None,
           extra_hypotheses=None) -> PoseResult:
    """Robust ``src -> dst`` rigid transform from padded correspondences (jit-able).

    Args:
      key: PRNG key (``[2]`` or a typed key); for a batch one key is split per item.
      src, dst: ``[..., N, 3]`` float points (metres).
      valid: ``[..., N]`` bool (default all True). Non-finite points are treated as invalid.
      weight: ``[..., N]`` non-negative confidence used in the refinement (default 1).
      cfg: :class:`RansacConfig` (static).
      verify: optional :class:`Verifier` (unbatched inputs only; ``vmap`` the caller): all
        hypotheses are ranked by ``verify.score``, the ``cfg.top_k`` best are refined on
        their match inliers, joined by ``verify.hypotheses``, refined by ``verify.refine``
        and ranked again; with ``verify.perturb`` the ``verify.perturb_top`` best are
        perturbed and the copies join the pool; the winner must pass the dense check (status
        ``rejected_by_verification`` otherwise).
      inlier_threshold: optional (traced) float32 scalar replacing ``cfg.inlier_threshold``
        (metres; unbatched inputs only), e.g. one that grows with the depth's error
        (:func:`depth_aware_threshold`).
      extra_hypotheses: optional ``(T [E, 4, 4], ok [E] bool)`` from another solver (e.g.
        PointDSC's refined pose and best seeds), with a verifier only: they join the
        verifier's candidates after the top ``cfg.top_k`` (as ``verify.hypotheses``;
        ``ok=False`` entries never win).
    Returns:
      :class:`PoseResult`. Deterministic for a given key. A pose is valid only with enough
      inliers in count (``min_inliers``) and fraction (``min_inlier_fraction``), spanning
      the object (``min_span``) and, with a verifier, passing its check (or, for a
      candidate without match support, passing its ``strong`` test).
    """
    src = jnp.asarray(src, jnp.float32)
    dst = jnp.asarray(dst, jnp.float32)
    if valid is None:
        valid = jnp.ones(src.shape[:-1], bool)
    valid = jnp.asarray(valid, bool)
    if weight is None:
        weight = jnp.ones(src.shape[:-1], jnp.float32)
    weight = jnp.asarray(weight, jnp.float32)
    batch = src.shape[:-2]
    if extra_hypotheses is not None and verify is None:
        raise ValueError("extra_hypotheses: got poses without a verifier, expected verify= "
                         "(only the dense check ranks another solver's poses)")
    if not batch:
        return _ransac_single(key, src, dst, valid, weight, cfg, verify, inlier_threshold,
                              extra_hypotheses)
    if inlier_threshold is not None:
        raise ValueError("inlier_threshold: got a value with batched src, expected unbatched "
                         "[N, 3] inputs (vmap the caller)")
    if verify is not None:
        raise ValueError(f"verify: got a verifier with batched src {src.shape}, expected "
                         "unbatched [N, 3] inputs (vmap the caller)")
    nb = 1
    for b in batch:
        nb *= b
    keys = jax.random.split(key, nb)
    flat = lambda a: a.reshape((nb,) + a.shape[len(batch):])
    out = jax.vmap(lambda k, s, d, v, w: _ransac_single(k, s, d, v, w, cfg))(
        keys, flat(src), flat(dst), flat(valid), flat(weight))
    return jax.tree_util.tree_map(lambda a: a.reshape(batch + a.shape[1:]), out)


_ransac_jit = jax.jit(ransac, static_argnames=("cfg",))


def solve_pose(key, src, dst, valid=None, weight=None, cfg: RansacConfig = RansacConfig()
               ) -> PoseResult:
    """Validated, jitted :func:`ransac` (host entry point; raises ``ValueError`` on bad
    shapes or dtypes)."""
    check_correspondences(src, dst, valid)
    if weight is not None and jnp.shape(weight) != jnp.shape(src)[:-1]:
        raise ValueError(f"weight: got shape {jnp.shape(weight)}, expected {jnp.shape(src)[:-1]}")
    return _ransac_jit(key, src, dst, valid, weight, cfg=cfg)


def depth_aware_threshold(base, depth_error, gain, z):
    """A distance tolerance that grows with the depth's own error: ``sqrt(base² + (gain *
    depth_error * z)²)`` (metres; ``z`` the typical depth of the points, metres). With
    ``depth_error = 0`` (exact depth) it is ``base``; a monocular depth map errs by a
    fraction of the depth, so two views of the same surface disagree by about that much
    times the distance."""
    return jnp.sqrt(jnp.square(jnp.float32(base)) + jnp.square(gain * depth_error * z))


def _fundamental(R, t, K_src, K_dst):
    """``F = K_dst^-T [t]x R K_src^-1``: ``x_dst^T F x_src = 0`` for the pixels of a point
    seen in both cameras (``X_dst = R X_src + t``)."""
    tx = jnp.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    return jnp.linalg.inv(K_dst).T @ (tx @ R) @ jnp.linalg.inv(K_src)


def _sampson(F, uv_src, uv_dst):
    """Sampson distance (pixels) of pixel pairs ``[N, 2]`` to the epipolar geometry ``F``."""
    xs = jnp.concatenate([uv_src, jnp.ones_like(uv_src[:, :1])], -1)
    xd = jnp.concatenate([uv_dst, jnp.ones_like(uv_dst[:, :1])], -1)
    Fx = xs @ F.T                                   # F x_src  [N, 3]
    Ftx = xd @ F                                    # F^T x_dst
    e = jnp.sum(xd * Fx, -1)
    den = Fx[:, 0] ** 2 + Fx[:, 1] ** 2 + Ftx[:, 0] ** 2 + Ftx[:, 1] ** 2
    return e / jnp.sqrt(jnp.maximum(den, 1e-12))


def refine_similarity(T, src, dst, w, uv_src, uv_dst, K_src, K_dst, *, depth_error,
                      max_scale: float = 0.15, pixel_sigma: float = 3.0,
                      point_sigma: float = 0.002, iters: int = 10,
                      epipolar_sigma: float | None = 0.5):
    """Refine a ``src -> dst`` pose with a relative scale, where the depth errs.

    Monocular depth gives each view its own scale error and a smooth distortion; the
    pixels of the matches do not err with it. The model is a bounded similarity
    ``dst ≈ s R src + t`` (``|log s| <= log(1 + max_scale)``: the object is the same size in
    both views, so ``s`` undoes their relative scale error) fitted by Levenberg-Marquardt to
    these residuals of each correspondence ``i`` (weight ``w_i``; 0 = unused), the 3-D one
    and the pixel ones each with a Geman-McClure weight (on the mean square per coordinate;
    the pixel weight from the reprojections) whose scale shrinks from 8 to 3 standard
    deviations over the iterations (graduated: a start a few degrees off puts right matches
    tens of pixels off):

    * 3-D: ``(s R src_i + t - dst_i) / sigma_i`` with ``sigma_i² = point_sigma² +
      depth_error² (|s src_i|² + |dst_i|²)``: the depth's stated error per point;
    * epipolar (with ``epipolar_sigma``): the Sampson distance (pixels) of
      ``(uv_src_i, uv_dst_i)`` to ``E = [t]x R`` over ``epipolar_sigma``, which reads no
      depth at all;
    * reprojection, both ways (pixels over ``pixel_sigma``): ``dst_i`` moved into the
      source camera and projected against ``uv_src_i``, and ``s R src_i + t`` projected
      into the destination camera against ``uv_dst_i``. A reprojection does not read the
      depth of the view it is projected into, nor the scale, so each sees one view's
      distortion instead of both; where the depth's smooth distortion tilts the surfaces,
      the rotation follows the matches' pixels.

    Args:
      T: ``[4, 4]`` initial pose (e.g. the verified RANSAC pose). src, dst: ``[N, 3]``
        metres; w: ``[N]``; uv_src, uv_dst: ``[N, 2]`` pixels of the points in their views
        with intrinsics K_src, K_dst ``[3, 3]``. depth_error: relative depth error (> 0;
        may be traced).
    Returns:
      ``(T [4, 4], s, ok)``: the rigid part ``[R, t]`` (it maps ``s * src`` onto ``dst``),
      the scale, and whether the fit ran (at least 6 weighted correspondences and a finite
      result); otherwise ``(T, 1, False)``.
    """
    src = jnp.asarray(src, jnp.float32)
    dst = jnp.asarray(dst, jnp.float32)
    w = jnp.maximum(jnp.asarray(w, jnp.float32), 0.0)
    lmax = float(np.log1p(max_scale))

    def state(x, R0, t0, l0):
        return so3_exp(x[:3]) @ R0, t0 + x[3:6], jnp.clip(l0 + x[6], -lmax, lmax)

    def project(K, p):
        z = jnp.maximum(p[:, 2:3], 1e-6)
        return (p[:, :2] / z) * jnp.stack([K[0, 0], K[1, 1]]) + jnp.stack([K[0, 2], K[1, 2]])

    def residuals(x, R0, t0, l0, wr):
        R, t, l = state(x, R0, t0, l0)
        sc = jnp.exp(l)
        p = sc * src @ R.T + t                      # query points in the reference camera
        back = (dst - t) @ R                        # reference points in the query camera
        sig = jnp.sqrt(point_sigma ** 2 + depth_error ** 2
                       * (sc * sc * jnp.sum(src * src, -1) + jnp.sum(dst * dst, -1)))
        r3 = (p - dst) / sig[:, None]
        # reprojections: blind to the depth of the view projected into (and to the scale)
        rq = (project(K_src, back) - uv_src) / pixel_sigma
        rr = (project(K_dst, p) - uv_dst) / pixel_sigma
        sw = jnp.sqrt(wr)
        parts = [(r3 * sw[:, :1]).ravel(), (rq * sw[:, 1:]).ravel(), (rr * sw[:, 1:]).ravel()]
        if epipolar_sigma is not None:
            tn = t / jnp.maximum(jnp.linalg.norm(t), 1e-9)
            re = _sampson(_fundamental(R, tn, K_src, K_dst), uv_src, uv_dst) / epipolar_sigma
            parts.append(re * sw[:, 1])
        return jnp.concatenate(parts)

    def robust(x, R0, t0, l0, c2):
        r = residuals(x, R0, t0, l0, jnp.ones((src.shape[0], 2), jnp.float32))
        n = src.shape[0]
        r3 = jnp.sum(r[:3 * n].reshape(n, 3) ** 2, -1) / 3.0
        r2 = (jnp.sum(r[3 * n:5 * n].reshape(n, 2) ** 2, -1)
              + jnp.sum(r[5 * n:7 * n].reshape(n, 2) ** 2, -1)) / 4.0
        gm = lambda q: (c2 / (c2 + q)) ** 2
        return jnp.stack([w * gm(r3), w * gm(r2)], -1)

    R0, t0 = T[:3, :3], T[:3, 3]
    zero = jnp.zeros(7, jnp.float32)

    def cost(x, R0, t0, l0, wr):
        r = residuals(x, R0, t0, l0, wr)
        return jnp.sum(r * r)

    def step(k, carry):
        R0, t0, l0, lam = carry
        # graduated robustness: the Geman-McClure scale starts at 8 standard deviations
        # (a start a few degrees off puts right matches tens of pixels off their
        # lines) and shrinks to 3
        c = jnp.maximum(3.0, 8.0 * 0.7 ** k.astype(jnp.float32))
        wr = robust(zero, R0, t0, l0, c * c)
        r = residuals(zero, R0, t0, l0, wr)
        J = jax.jacfwd(residuals)(zero, R0, t0, l0, wr)                      # [M, 7]
        H = J.T @ J
        g = J.T @ r
        dx = -jnp.linalg.solve(H + lam * (jnp.diag(jnp.diag(H)) + 1e-6 * jnp.eye(7)), g)
        better = cost(dx, R0, t0, l0, wr) < jnp.sum(r * r)
        better = better & jnp.all(jnp.isfinite(dx))
        R1, t1, l1 = state(jnp.where(better, dx, zero), R0, t0, l0)
        return R1, t1, l1, jnp.where(better, lam * 0.3, lam * 4.0)

    R, t, l, _ = jax.lax.fori_loop(0, iters, step, (R0, t0, jnp.float32(0.0), jnp.float32(1e-3)))
    ok = (jnp.sum(w > 0) >= 6) & jnp.all(jnp.isfinite(R)) & jnp.all(jnp.isfinite(t))
    ok = ok & jnp.isfinite(l)
    Tn = se3(R, t)
    return jnp.where(ok, Tn, T), jnp.where(ok, jnp.exp(l), 1.0), ok
