"""What is measured per pair: the record of one estimate (:func:`pair_record`: identity,
reference, viewpoint, status, every BOP error, the symmetric rotation error and the
false-valid flag) and the summaries of record lists (:func:`summarize_records`,
:func:`summarize_records_by`).

A **false-valid** pose is a valid estimate whose rotation error to the closest symmetric
equivalent of the truth exceeds :data:`FALSE_VALID_DEG` degrees.
"""

from __future__ import annotations

import math
from typing import Mapping, Sequence

import numpy as np

from singref6d_jax.evaluate.pairs import EvalSample
from singref6d_jax.metrics.pose import (EvalModel, pose_errors, rotation_error_rad, summarize,
                                        summarize_by)
from singref6d_jax.status import OK, STATUS_NAMES, status_name

__all__ = ["FALSE_VALID_DEG", "FAILURE_STATUSES", "ROTATION_RECALL_DEG", "sym_rotation_error",
           "ceiling_pose", "pair_record", "rotation_figures", "summarize_records",
           "summarize_records_by"]

FALSE_VALID_DEG = 30.0      # a valid pose farther than this from the truth is "false-valid"
FAILURE_STATUSES = STATUS_NAMES[1:]
ROTATION_RECALL_DEG = (5.0, 15.0, 30.0)   # rotation-only recalls of the summaries


def sym_rotation_error(T_est, T_gt, model: EvalModel) -> float:
    """Geodesic rotation error (radians) to the closest symmetric equivalent of ``T_gt``
    (``min_S angle(R_est, R_gt R_S)`` over the model's symmetries; the plain error for an
    asymmetric object)."""
    Re = np.asarray(T_est, np.float64)[:3, :3]
    Rg = np.asarray(T_gt, np.float64)[:3, :3]
    if model.syms is None:
        return rotation_error_rad(Re, Rg)
    Rs = np.asarray(model.syms[0], np.float64).reshape(-1, 3, 3)
    M = np.einsum("ji,sjk->sik", Re, np.einsum("ij,sjk->sik", Rg, Rs))   # R_est^T R_gt R_S
    w = np.stack([M[:, 2, 1] - M[:, 1, 2], M[:, 0, 2] - M[:, 2, 0], M[:, 1, 0] - M[:, 0, 1]], -1)
    ang = np.arctan2(np.linalg.norm(w, axis=-1), np.trace(M, axis1=1, axis2=2) - 1.0)
    return float(ang.min())


def ceiling_pose(s: EvalSample, factor_q: np.ndarray, factor_r: np.ndarray) -> np.ndarray:
    """The query pose a perfect rigid method reaches on corrupted depths: ``[4, 4]``.

    The depth the pose stage saw is ``depth * factor`` in each view
    (:func:`singref6d_jax.data.depth_noise.corrupt_pair`). Every query object pixel with
    depth is back-projected with the true depth (``X_q``) and the corrupted one
    (``X_q * factor_q``); its true reference-camera point ``X_r = R X_q + t`` (the
    ground-truth ``T_q2r = T_ref inv(T_gt)``) is corrupted by the reference factor at its
    projection (``X_r * factor_r``; clipped to the frame). With the ground-truth rotation
    ``R``, the translation that best aligns the corrupted correspondences (least squares,
    all points weighted equally) is ``mean(X_r' - R X_q')``; the pose returned is
    ``inv([R, t']) @ T_ref``. It is the ground truth for exact depth (factors 1), and its
    errors are the part of a depth error that no rigid registration removes: the
    "ceiling" of an evaluation condition."""
    T_gt = np.asarray(s.T_gt, np.float64)
    T_ref = np.asarray(s.T_ref, np.float64)
    T_q2r = T_ref @ np.linalg.inv(T_gt)
    R, t = T_q2r[:3, :3], T_q2r[:3, 3]
    d = np.asarray(s.query_depth, np.float64)
    vv, uu = np.nonzero(np.asarray(s.query_mask) & (d > 0))
    if vv.size == 0:
        return T_gt.copy()
    z = d[vv, uu]
    Kq = np.asarray(s.K_query, np.float64)
    Xq = np.stack([(uu - Kq[0, 2]) * z / Kq[0, 0], (vv - Kq[1, 2]) * z / Kq[1, 1], z], -1)
    Xq_c = Xq * np.asarray(factor_q, np.float64)[vv, uu, None]
    Xr = Xq @ R.T + t
    Kr = np.asarray(s.K_ref, np.float64)
    zr = np.maximum(Xr[:, 2], 1e-9)
    H, W = np.shape(factor_r)
    ur = np.clip(np.rint(Kr[0, 0] * Xr[:, 0] / zr + Kr[0, 2]), 0, W - 1).astype(int)
    vr = np.clip(np.rint(Kr[1, 1] * Xr[:, 1] / zr + Kr[1, 2]), 0, H - 1).astype(int)
    Xr_c = Xr * np.asarray(factor_r, np.float64)[vr, ur, None]
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.mean(Xr_c - Xq_c @ R.T, axis=0)
    return np.linalg.inv(T) @ T_ref


def pair_record(s: EvalSample, out: Mapping, i: int, model: EvalModel, dt: float,
                factors: tuple | None = None) -> dict:
    """The record of pair ``s``, the ``i``-th output of one ``infer`` batch ``out``.

    ``model``: the object's :class:`~singref6d_jax.metrics.pose.EvalModel`; ``dt``: the
    seconds attributed to this pair (``time_s``). The keys are listed in
    :func:`~singref6d_jax.evaluate.loop.evaluate_pairs`; errors are in metres / radians /
    pixels as :func:`~singref6d_jax.metrics.pose.pose_errors` gives them. ``factors``:
    ``(factor_query, factor_ref)`` of a depth-noise condition (the depth the pose stage saw
    was the dataset's times these): the record then holds ``ceiling``, the errors of
    :func:`ceiling_pose`, and ``scale_q2r`` when ``out`` has it. Raises ``ValueError`` when
    ``valid`` and ``status`` disagree (valid exactly when status ok).
    """
    valid = bool(np.asarray(out["valid"])[i])
    code = int(np.asarray(out["status"])[i])
    status = status_name(code)
    if valid != (code == OK):
        raise ValueError(f"infer output: pair {s.index} has valid={valid} but status "
                         f"{status!r}, expected status 'ok' exactly for valid poses")
    confidence = float(np.asarray(out["confidence"])[i]) if valid else 0.0
    T_est = np.asarray(out["T_query"], np.float64)[i]
    n_inl = int(np.asarray(out["num_inliers"])[i])
    n_m = int(np.asarray(out["matches"].valid)[i].sum())
    err = pose_errors(T_est, s.T_gt, model, s.K_query, depth_test=s.query_depth, valid=valid)
    rec = {"pair": s.index, "scene_id": s.scene_id, "im_id": s.im_id, "obj_id": s.obj_id,
           "ref_scene_id": s.ref_key[0], "ref_im_id": s.ref_key[1], "ref_gt_id": s.ref_key[2],
           "geodesic_rad": s.geodesic, "bin": s.bin, **{f"tag_{k}": v for k, v in
                                                       s.tags.items()},
           "valid": valid, "status": status, "confidence": confidence,
           "num_matches": n_m, "num_inliers": n_inl, "score": confidence, "time_s": dt,
           "T_est": T_est.tolist(), "T_gt": np.asarray(s.T_gt, np.float64).tolist()}
    rec.update(err)
    rec["re_sym"] = sym_rotation_error(T_est, s.T_gt, model) if valid else math.inf
    rec["false_valid"] = bool(valid and math.degrees(rec["re_sym"]) > FALSE_VALID_DEG)
    if "scale_q2r" in out:
        rec["scale_q2r"] = float(np.asarray(out["scale_q2r"])[i])
    if factors is not None:
        T_c = ceiling_pose(s, *factors)
        ce = pose_errors(T_c, s.T_gt, model, s.K_query, depth_test=s.query_depth)
        rec["ceiling"] = {k: ce[k] for k in ("vsd", "mssd", "mspd_640", "add_0.1d",
                                              "diameter", "re", "te")}
        rec["ceiling"]["T"] = T_c.tolist()
    return rec


def rotation_figures(records: Sequence[Mapping]) -> dict:
    """Rotation-only figures of records: ``rot_recall_5`` / ``_15`` / ``_30`` (fractions of
    ALL pairs whose pose is valid with ``re_sym`` at most that many degrees; failures count
    as misses) and ``re_sym_deg_median`` (over the valid poses; ``None`` without any)."""
    n = max(len(records), 1)
    re = np.asarray([math.degrees(r["re_sym"]) if r.get("valid", True) else math.inf
                     for r in records], np.float64)
    out = {f"rot_recall_{a:g}": float(np.sum(re <= a) / n) for a in ROTATION_RECALL_DEG}
    fin = re[np.isfinite(re)]
    out["re_sym_deg_median"] = float(np.median(fin)) if fin.size else None
    return out


def summarize_records(records: Sequence[Mapping]) -> dict:
    """:func:`~singref6d_jax.metrics.pose.summarize` plus the status counts of
    :func:`pair_record` records: ``false_valid`` (valid poses whose rotation error to the
    closest symmetric equivalent exceeds :data:`FALSE_VALID_DEG`), ``failed`` and
    ``failures_by_status`` (``{status name: pairs}`` over every failure code, adding up to
    ``failed``)."""
    out = summarize(records)
    fails = {n: 0 for n in FAILURE_STATUSES}
    for r in records:
        if not r.get("valid", True):
            st = r.get("status", "unknown")
            fails[st] = fails.get(st, 0) + 1
    out["false_valid"] = int(sum(bool(r.get("false_valid", False)) for r in records))
    out["failed"] = out["count"] - out["valid_count"]
    out["failures_by_status"] = fails
    if records and all("re_sym" in r for r in records):
        out.update(rotation_figures(records))
    if records and all("ceiling" in r for r in records):
        ce = summarize([r["ceiling"] for r in records])
        out["ceiling"] = {k: ce[k] for k in ("ar", "ar_vsd", "ar_mssd", "ar_mspd", "add_0.1d",
                                             "te_m_median")}
    return out


def summarize_records_by(records: Sequence[Mapping], groups: Sequence) -> dict:
    """:func:`summarize_records` per group label, in first-appearance order."""
    return summarize_by(records, groups, fn=summarize_records)
