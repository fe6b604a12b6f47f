"""PointDSC's training losses (official ``libs/loss.py``) on padded correspondence sets, and
the metrics of its trainer (inlier precision / recall / F1, registration recall).

Every function takes the ``valid [B, N]`` mask of the padded slots and ignores the padded
ones; with every slot valid each loss equals the official value (``tests/
test_train_registration.py`` against the torch restatement in ``testing/references.py``).
Plain ``jnp``, jit-able, differentiable in ``logits`` / ``M`` / ``trans``.

What "ignored" means where the official averages over the batch:

* :func:`classification_loss`: BCE with logits, averaged over the valid slots of the whole
  batch; ``balanced`` weighs the positives by ``#neg / #pos`` counted over the valid slots of
  the whole batch (the official counts over the whole batch too), each count as
  ``max(count - 1, 0) + 1``.
* :func:`spectral_matching_loss`: ``gt_M = l lᵀ`` with a zero diagonal; balanced: per pair
  of the batch the mean squared error of ``M`` against 1 over the inlier-inlier entries and
  against 0 over the other entries of the valid block (diagonal included, as the official's
  ``1 - gt_M``), each normalised by ``max(count - 1, 0) + 1``, averaged over the pairs that
  have a valid slot; unbalanced: the mean of ``(M - gt_M)²`` over the valid entries of the
  batch (the official ``MSELoss`` over ``B x N x N``).
* :func:`transformation_loss`: per pair with at least one predicted inlier (``logit > 0``
  on a valid slot), the mean over its valid slots of ``|R src + t - dst|²``; summed and
  divided by the number of pairs with a valid slot (the official divides by ``bs``). For
  ``bs > 1`` the official code subtracts the whole batch's targets from each pair's warped
  points (``warp_src_keypts - tgt_keypts`` broadcasts over the batch); this is the per-pair
  form of ``testing/references.py`` (the two agree at ``bs = 1``). The release trains
  with weight 0 on it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["classification_loss", "spectral_matching_loss", "transformation_loss",
           "classification_metrics", "registration_metrics", "rotation_error_deg"]


def _f(x):
    return jnp.asarray(x, jnp.float32)


def _mask(valid, shape):
    return (jnp.ones(shape, bool) if valid is None else jnp.asarray(valid, bool))


def _count(x):
    """The official ``relu(x - 1) + 1`` (a count of at least 1, differentiable nowhere)."""
    return jax.nn.relu(x - 1.0) + 1.0


def classification_loss(logits, labels, valid=None, balanced: bool = False):
    """``ClassificationLoss``: BCE with logits of ``logits [B, N]`` against ``labels [B, N]``
    (bool / 0-1) over the valid slots; ``balanced``: positive weight ``#neg / #pos``."""
    x = _f(logits)
    valid = _mask(valid, x.shape)
    w = valid.astype(jnp.float32)
    y = jnp.asarray(labels, jnp.float32) * w
    pos = jax.nn.softplus(-x)          # -log sigmoid(x)
    neg = jax.nn.softplus(x)           # -log (1 - sigmoid(x))
    if balanced:
        pw = _count(jnp.sum((1.0 - y) * w)) / _count(jnp.sum(y))
    else:
        pw = 1.0
    per = pw * y * pos + (1.0 - y) * neg
    return jnp.sum(per * w) / jnp.maximum(jnp.sum(w), 1.0)


def spectral_matching_loss(M, labels, valid=None, balanced: bool = False):
    """``SpectralMatchingLoss`` of ``M [B, N, N]`` against the inlier-pair indicator of
    ``labels [B, N]`` (see the module docstring for the masked means)."""
    M = _f(M)
    B, N = M.shape[:2]
    valid = _mask(valid, (B, N))
    l = jnp.asarray(labels, bool) & valid
    eye = jnp.eye(N, dtype=bool)
    gt = (l[:, :, None] & l[:, None, :] & ~eye).astype(jnp.float32)
    vv = (valid[:, :, None] & valid[:, None, :]).astype(jnp.float32)
    if balanced:
        p = jnp.sum(jnp.square(M - 1.0) * gt, (1, 2)) / _count(jnp.sum(gt, (1, 2)))
        ng = (1.0 - gt) * vv
        n = jnp.sum(jnp.square(M) * ng, (1, 2)) / _count(jnp.sum(ng, (1, 2)))
        has = jnp.any(valid, -1).astype(jnp.float32)
        return jnp.sum((0.5 * p + 0.5 * n) * has) / jnp.maximum(jnp.sum(has), 1.0)
    return jnp.sum(jnp.square(M - gt) * vv) / jnp.maximum(jnp.sum(vv), 1.0)


def _transform(T, p):
    return jnp.einsum("bij,bnj->bni", T[:, :3, :3], p) + T[:, None, :3, 3]


def transformation_loss(trans, src, dst, logits, valid=None):
    """``TransformationLoss``'s loss: ``trans [B, 4, 4]`` against ``src, dst [B, N, 3]``
    (the same units), for the pairs with a predicted inlier (``logits > 0``)."""
    T, src, dst = _f(trans), _f(src), _f(dst)
    valid = _mask(valid, src.shape[:2])
    w = valid.astype(jnp.float32)
    r2 = jnp.sum(jnp.square(_transform(T, src) - dst), -1)
    per = jnp.sum(jnp.where(valid, r2, 0.0), -1) / jnp.maximum(jnp.sum(w, -1), 1.0)
    pred = jnp.any((_f(logits) > 0) & valid, -1)
    has = jnp.any(valid, -1)
    return jnp.sum(jnp.where(pred & has, per, 0.0)) / jnp.maximum(
        jnp.sum(has.astype(jnp.float32)), 1.0)


def classification_metrics(logits, labels, valid=None) -> dict:
    """Inlier ``precision``, ``recall`` and ``f1`` of ``logits > 0`` against ``labels`` over
    the valid slots of the whole batch (micro-averaged; 0 where a denominator is 0, as
    scikit-learn's ``zero_division`` default gives), and ``inlier_ratio`` (the labels' mean).
    The official trainer scores the first pair of each batch only."""
    x = _f(logits)
    valid = _mask(valid, x.shape)
    y = jnp.asarray(labels, bool) & valid
    p = (x > 0) & valid
    tp = jnp.sum(p & y).astype(jnp.float32)
    npred = jnp.sum(p).astype(jnp.float32)
    npos = jnp.sum(y).astype(jnp.float32)
    prec = jnp.where(npred > 0, tp / jnp.maximum(npred, 1.0), 0.0)
    rec = jnp.where(npos > 0, tp / jnp.maximum(npos, 1.0), 0.0)
    f1 = jnp.where(prec + rec > 0, 2 * prec * rec / jnp.maximum(prec + rec, 1e-12), 0.0)
    ratio = npos / jnp.maximum(jnp.sum(valid).astype(jnp.float32), 1.0)
    return {"precision": prec, "recall": rec, "f1": f1, "inlier_ratio": ratio}


def rotation_error_deg(R, R_gt):
    """``acos(clip((tr(Rᵀ R_gt) - 1) / 2, -1, 1))`` in degrees, ``[...]``."""
    tr = jnp.einsum("...ij,...ij->...", _f(R), _f(R_gt))
    return jnp.degrees(jnp.arccos(jnp.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


def registration_metrics(T, T_gt, re_thre_deg: float = 15.0, te_thre_m: float = 0.03,
                         weight=None) -> dict:
    """Registration recall as the official ``TransformationLoss`` scores it: a pair is
    registered when its rotation error is below ``re_thre_deg`` and its translation error
    below ``te_thre_m`` (metres). Returns the per-pair ``re`` (deg), ``te`` (m) and ``ok``
    and their means (``rr`` in [0, 1], ``re_mean``, ``te_mean``) over ``weight [B]`` (default
    all pairs; a non-finite pose counts as not registered)."""
    T, T_gt = _f(T), _f(T_gt)
    re = rotation_error_deg(T[..., :3, :3], T_gt[..., :3, :3])
    te = jnp.linalg.norm(T[..., :3, 3] - T_gt[..., :3, 3], axis=-1)
    fin = jnp.all(jnp.isfinite(T), (-2, -1))
    ok = fin & (re < np.float32(re_thre_deg)) & (te < np.float32(te_thre_m))
    w = jnp.ones(ok.shape, jnp.float32) if weight is None else _f(weight)
    n = jnp.maximum(jnp.sum(w), 1.0)
    return {"re": re, "te": te, "ok": ok,
            "rr": jnp.sum(ok * w) / n,
            "re_mean": jnp.sum(jnp.where(fin, re, 0.0) * w) / n,
            "te_mean": jnp.sum(jnp.where(fin, te, 0.0) * w) / n}
