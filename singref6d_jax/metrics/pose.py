"""6D pose errors and recalls as defined by the BOP benchmark (2019+), plus ADD(-S).

Host-side NumPy in float64; everything in **metres** and **radians** (the BOP toolkit
works in millimetres: its δ = 15 mm is ``delta=0.015`` here, its model and symmetry
translations are converted by the loaders).

Definitions (``../shared/DESIGN.md`` §7, Hodan et al. ECCV'18/'20, ``bop_toolkit``):

* **VSD** — render the model depth at the estimated and ground-truth poses, convert the
  estimated, ground-truth and test depth images to distance-from-camera images, estimate
  visibility masks with tolerance ``delta`` (BOP19 mode: the object counts as visible where
  the test depth is missing), and for each misalignment tolerance ``tau`` (a fraction of
  the diameter) ``e = (#{p in V_gt ∩ V_est : |D_gt - D_est| / diam >= tau}
  + |V_gt ∪ V_est| - |V_gt ∩ V_est|) / |V_gt ∪ V_est|`` (step cost; ``e = 1`` when the
  union is empty). ``tau`` and the correctness threshold both run over 0.05 … 0.50, so the
  VSD average recall averages 10 × 10 = 100 recalls.
* **MSSD** — ``min_S max_x ||T_est x - T_gt S x||`` over model points ``x`` and symmetry
  transforms ``S``; correct below ``th × diameter``, ``th`` = 0.05 … 0.50.
* **MSPD** — the same in pixels after projection with ``K``; the error is multiplied by
  ``640 / image width`` (equivalently the BOP thresholds 5 … 50 px are scaled by
  ``width / 640``), correct below 5, 10, …, 50 px.
* **AR** = mean of the three average recalls.
* **ADD** — mean ``||T_est x - T_gt x||``; **ADD-S** — mean over ground-truth points of
  the distance to the nearest estimated point (the BOP toolkit's ``adi`` direction);
  ADD(S)-0.1d uses ADD-S for objects with any symmetry and ADD otherwise, correct below
  ``0.1 × diameter``.

A pose counts as correct when its error is **strictly** below the threshold, as in the
BOP toolkit. A failed estimate (``valid=False``) gets infinite errors (VSD error 1), so it
counts as incorrect everywhere.

Symmetries: the identity, each discrete symmetry, and each continuous symmetry
discretised as in ``bop_toolkit_lib.misc.get_symmetry_transformations``: with
``max_sym_disc_step = 0.01`` (a fraction of the diameter that the vertex farthest from the
axis may travel between consecutive rotations), the full turn is split into
``ceil(pi / 0.01) = 315`` equal steps of ``2 pi / 315 ≈ 0.0199`` rad; every discrete
transform is combined with every discretised continuous one (``S = C ∘ D``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import numpy as np

from singref6d_jax.metrics.render import depth_to_distance, mesh_arrays, render_depth

__all__ = [
    "VSD_DELTA", "VSD_TAUS", "VSD_THRESHOLDS", "MSSD_THRESHOLDS", "MSPD_THRESHOLDS",
    "ADD_THRESHOLD", "MAX_SYM_DISC_STEP",
    "symmetry_transforms", "EvalModel", "points_diameter",
    "add_error", "adds_error", "mssd_error", "mspd_error", "vsd_error", "vsd_from_depths",
    "rotation_error_rad", "translation_error_m",
    "pose_errors", "recall", "summarize", "summarize_by",
]

VSD_DELTA = 0.015                                                   # metres (15 mm)
VSD_TAUS = tuple(round(0.05 * k, 2) for k in range(1, 11))          # × diameter
VSD_THRESHOLDS = VSD_TAUS                                           # VSD error values
MSSD_THRESHOLDS = VSD_TAUS                                          # × diameter
MSPD_THRESHOLDS = tuple(float(5 * k) for k in range(1, 11))         # pixels at width 640
ADD_THRESHOLD = 0.1                                                 # × diameter
MAX_SYM_DISC_STEP = 0.01                                            # fraction of diameter


# ----------------------------------------------------------------------------- helpers
def _pose(T, name: str) -> np.ndarray:
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name}: got shape {T.shape}, expected a [4, 4] object->camera pose")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: got non-finite entries, expected a finite pose")
    return T


def _points(pts, name: str = "pts") -> np.ndarray:
    pts = np.asarray(pts, np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise ValueError(f"{name}: got shape {pts.shape}, expected [N, 3] model points "
                         "(metres) with N > 0")
    if not np.all(np.isfinite(pts)):
        raise ValueError(f"{name}: got non-finite values, expected finite metres")
    return pts


def _K(K) -> np.ndarray:
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or abs(K[0, 0] * K[1, 1]) < 1e-12:
        raise ValueError(f"K: got shape {K.shape}, expected finite [3, 3] intrinsics with "
                         "fx, fy != 0")
    return K


def _syms(syms) -> tuple[np.ndarray, np.ndarray]:
    if syms is None:
        return np.eye(3)[None], np.zeros((1, 3))
    try:
        R, t = syms
    except (TypeError, ValueError):
        raise ValueError("syms: expected a (R [S,3,3], t [S,3]) pair from "
                         "symmetry_transforms") from None
    R = np.asarray(R, np.float64)
    t = np.asarray(t, np.float64)
    if R.ndim != 3 or R.shape[1:] != (3, 3) or t.shape != (R.shape[0], 3) or R.shape[0] == 0:
        raise ValueError(f"syms: got R {R.shape} and t {t.shape}, expected [S,3,3] and [S,3]"
                         " with S > 0")
    return R, t


def _diameter(diameter) -> float:
    d = float(diameter)
    if not (np.isfinite(d) and d > 0):
        raise ValueError(f"diameter: got {diameter!r}, expected a positive length in metres")
    return d


def _rodrigues(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * (Kx @ Kx)


# -------------------------------------------------------------------------- symmetries
def symmetry_transforms(symmetries_discrete: Iterable = (),
                        symmetries_continuous: Iterable = (), *,
                        max_sym_disc_step: float = MAX_SYM_DISC_STEP
                        ) -> tuple[np.ndarray, np.ndarray]:
    """The discretised set of model symmetries (identity first).

    Args:
      symmetries_discrete: iterable of ``[4, 4]`` (or flat 16) object-frame transforms
        with translations in **metres**.
      symmetries_continuous: iterable of ``{"axis": [3], "offset": [3] (metres)}`` dicts
        or ``(axis, offset)`` pairs: rotations about the line ``offset + s * axis``.
      max_sym_disc_step: BOP's parameter (fraction of the diameter), see module docstring.
    Returns:
      ``(R [S, 3, 3], t [S, 3])`` float64; ``S = (1 + n_discrete) * n_steps`` when a
      continuous symmetry is present (``n_steps`` per continuous symmetry, identity
      included), else ``1 + n_discrete``.
    """
    if not (np.isfinite(max_sym_disc_step) and max_sym_disc_step > 0):
        raise ValueError(f"max_sym_disc_step: got {max_sym_disc_step!r}, expected > 0")
    disc = [(np.eye(3), np.zeros(3))]
    for k, s in enumerate(symmetries_discrete):
        M = np.asarray(s, np.float64)
        if M.size != 16 or not np.all(np.isfinite(M)):
            raise ValueError(f"symmetries_discrete[{k}]: got shape {M.shape}, expected a "
                             "finite 4x4 (or flat 16) transform")
        M = M.reshape(4, 4)
        R = M[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
            raise ValueError(f"symmetries_discrete[{k}]: rotation block is not orthonormal")
        disc.append((R, M[:3, 3].copy()))
    cont = []
    for k, s in enumerate(symmetries_continuous):
        if isinstance(s, Mapping):
            if "axis" not in s or "offset" not in s:
                raise ValueError(f"symmetries_continuous[{k}]: got keys {sorted(s)}, "
                                 "expected 'axis' and 'offset'")
            axis, offset = s["axis"], s["offset"]
        else:
            axis, offset = s
        axis = np.asarray(axis, np.float64).reshape(-1)
        offset = np.asarray(offset, np.float64).reshape(-1)
        if axis.shape != (3,) or offset.shape != (3,) or np.linalg.norm(axis) < 1e-12:
            raise ValueError(f"symmetries_continuous[{k}]: got axis {axis.tolist()} offset "
                             f"{offset.tolist()}, expected a non-zero 3-vector axis and a "
                             "3-vector offset")
        n_steps = int(math.ceil(math.pi / max_sym_disc_step))
        step = 2.0 * math.pi / n_steps
        for i in range(n_steps):
            R = _rodrigues(axis, i * step)
            cont.append((R, offset - R @ offset))
    if cont:
        Rs = [Rc @ Rd for (Rd, _) in disc for (Rc, _) in cont]
        ts = [Rc @ td + tc for (_, td) in disc for (Rc, tc) in cont]
    else:
        Rs = [R for R, _ in disc]
        ts = [t for _, t in disc]
    return np.stack(Rs), np.stack(ts)


# ------------------------------------------------------------------------ eval model
@dataclass(frozen=True, eq=False)
class EvalModel:
    """What the pose metrics need to know about one object model (metres).

    From a loader's ``ObjectInfo`` ``o``::

        EvalModel.from_mesh(o.load_mesh(), diameter=o.diameter,
                            symmetries_discrete=o.symmetries_discrete,
                            symmetries_continuous=o.symmetries_continuous)

    Attributes:
      pts: ``[N, 3]`` model points (the mesh vertices, or BOP's ``models_eval``).
      vertices, faces: the mesh for VSD rendering.
      diameter: metres (the max distance between model points, or ``models_info``).
      syms: ``(R [S,3,3], t [S,3])`` from :func:`symmetry_transforms`.
      symmetric: True when the object has any symmetry (ADD-S is used for ADD(S)-0.1d).
    """
    pts: np.ndarray
    vertices: np.ndarray
    faces: np.ndarray
    diameter: float
    syms: tuple = field(default=None)
    symmetric: bool = False

    @classmethod
    def from_mesh(cls, mesh, *, diameter: float | None = None,
                  symmetries_discrete: Iterable = (), symmetries_continuous: Iterable = (),
                  pts=None, max_sym_disc_step: float = MAX_SYM_DISC_STEP) -> "EvalModel":
        """Build from a ``trimesh.Trimesh`` or ``(vertices, faces)`` in metres.
        ``diameter=None`` computes the exact max distance between vertices (convex hull)."""
        V, F = mesh_arrays(mesh)
        sd, sc = list(symmetries_discrete), list(symmetries_continuous)
        P = _points(V if pts is None else pts, "pts")
        d = _diameter(points_diameter(V) if diameter is None else diameter)
        syms = symmetry_transforms(sd, sc, max_sym_disc_step=max_sym_disc_step)
        return cls(pts=P, vertices=V, faces=F, diameter=d, syms=syms,
                   symmetric=bool(sd or sc))


def points_diameter(pts) -> float:
    """Max pairwise distance of a point set (metres), via its convex hull when possible."""
    P = _points(pts)
    try:
        from scipy.spatial import ConvexHull

        P = P[ConvexHull(P).vertices] if len(P) > 4 else P
    except Exception:  # degenerate (flat) point sets: brute force below
        pass
    best = 0.0
    for i in range(0, len(P), 512):
        dd = np.linalg.norm(P[i:i + 512, None] - P[None], axis=-1)
        best = max(best, float(dd.max()))
    return best


# ------------------------------------------------------------------------ pose errors
def _apply(T, pts):
    return pts @ T[:3, :3].T + T[:3, 3]


def add_error(T_est, T_gt, pts) -> float:
    """ADD (metres): mean distance between corresponding model points at both poses."""
    T_est, T_gt, pts = _pose(T_est, "T_est"), _pose(T_gt, "T_gt"), _points(pts)
    return float(np.linalg.norm(_apply(T_est, pts) - _apply(T_gt, pts), axis=1).mean())


def adds_error(T_est, T_gt, pts) -> float:
    """ADD-S (metres): mean over ground-truth-posed points of the distance to the nearest
    estimated-posed point (BOP ``adi``)."""
    from scipy.spatial import cKDTree

    T_est, T_gt, pts = _pose(T_est, "T_est"), _pose(T_gt, "T_gt"), _points(pts)
    d, _ = cKDTree(_apply(T_est, pts)).query(_apply(T_gt, pts), k=1)
    return float(np.mean(d))


def _sym_chunks(R, t, n_pts, budget=4_000_000):
    step = max(1, budget // max(1, 3 * n_pts))
    for a in range(0, R.shape[0], step):
        yield R[a:a + step], t[a:a + step]


def mssd_error(T_est, T_gt, pts, syms=None) -> float:
    """MSSD (metres): ``min over symmetries of max over points ||T_est x - T_gt S x||``."""
    T_est, T_gt, pts = _pose(T_est, "T_est"), _pose(T_gt, "T_gt"), _points(pts)
    R, t = _syms(syms)
    pe = _apply(T_est, pts)
    best = np.inf
    for Rs, ts in _sym_chunks(R, t, len(pts)):
        Rg = T_gt[:3, :3] @ Rs                                  # [s, 3, 3]
        tg = ts @ T_gt[:3, :3].T + T_gt[:3, 3]                  # [s, 3]
        pg = np.einsum("sij,nj->sni", Rg, pts) + tg[:, None]
        e = np.linalg.norm(pe[None] - pg, axis=-1).max(axis=1)
        best = min(best, float(e.min()))
    return best


def _proj(K, P):
    z = P[..., 2]
    ok = np.abs(z) > 1e-12
    q = P @ K.T
    uv = q[..., :2] / np.where(ok, z, 1.0)[..., None]
    return np.where(ok[..., None], uv, np.inf)


def mspd_error(T_est, T_gt, K, pts, syms=None) -> float:
    """MSPD (pixels, not normalised by the width): ``min_S max_x ||proj(T_est x) -
    proj(T_gt S x)||``. Multiply by ``640 / W`` for the BOP thresholds."""
    T_est, T_gt, pts = _pose(T_est, "T_est"), _pose(T_gt, "T_gt"), _points(pts)
    K = _K(K)
    R, t = _syms(syms)
    ue = _proj(K, _apply(T_est, pts))
    best = np.inf
    for Rs, ts in _sym_chunks(R, t, len(pts)):
        Rg = T_gt[:3, :3] @ Rs
        tg = ts @ T_gt[:3, :3].T + T_gt[:3, 3]
        ug = _proj(K, np.einsum("sij,nj->sni", Rg, pts) + tg[:, None])
        with np.errstate(invalid="ignore"):
            d = np.linalg.norm(ue[None] - ug, axis=-1)
        d = np.where(np.isnan(d), np.inf, d)
        best = min(best, float(d.max(axis=1).min()))
    return best


def vsd_from_depths(depth_est, depth_gt, depth_test, K, diameter, *, delta: float = VSD_DELTA,
                    taus: Sequence[float] = VSD_TAUS, cost: str = "step") -> np.ndarray:
    """VSD errors from already rendered model depths.

    Args:
      depth_est, depth_gt: ``[H, W]`` model depth (metres, 0 = not covered) rendered at the
        estimated / ground-truth pose.
      depth_test: ``[H, W]`` depth of the test image (metres, 0 = missing).
      K: ``[3, 3]``. diameter: metres. delta: visibility tolerance (metres).
      taus: misalignment tolerances as fractions of the diameter.
      cost: ``"step"`` (BOP 2019+) or ``"tlinear"`` (truncated linear, ECCVW'16).
    Returns:
      float64 ``[len(taus)]`` errors in ``[0, 1]``.
    """
    de = np.asarray(depth_est, np.float64)
    dg = np.asarray(depth_gt, np.float64)
    dt = np.asarray(depth_test, np.float64)
    if de.ndim != 2 or de.shape != dg.shape or de.shape != dt.shape:
        raise ValueError(f"depth_est/depth_gt/depth_test: got shapes {de.shape}, {dg.shape}, "
                         f"{dt.shape}, expected three equal [H, W] depth images")
    for name, d in (("depth_est", de), ("depth_gt", dg), ("depth_test", dt)):
        if not np.all(np.isfinite(d)) or d.min() < 0:
            raise ValueError(f"{name}: got non-finite or negative values, expected metres >= 0")
    diam = _diameter(diameter)
    if not (np.isfinite(delta) and delta >= 0):
        raise ValueError(f"delta: got {delta!r}, expected a non-negative distance in metres")
    if cost not in ("step", "tlinear"):
        raise ValueError(f"cost: got {cost!r}, expected 'step' or 'tlinear'")
    taus = np.asarray(taus, np.float64).reshape(-1)
    if taus.size == 0 or not np.all(taus > 0):
        raise ValueError(f"taus: got {taus.tolist()}, expected positive fractions of diameter")
    K = _K(K)
    xe, xg, xt = depth_to_distance(de, K), depth_to_distance(dg, K), depth_to_distance(dt, K)
    # BOP19 visibility: the model is visible where it is not behind the test surface by
    # more than delta, or where the test depth is missing.
    vis_gt = (dg > 0) & ((xg - xt <= delta) | (dt == 0))
    vis_est = (de > 0) & ((xe - xt <= delta) | (dt == 0))
    vis_est |= vis_gt & (de > 0)
    inter = vis_gt & vis_est
    n_union = int((vis_gt | vis_est).sum())
    if n_union == 0:
        return np.ones(taus.size)
    n_comp = n_union - int(inter.sum())
    dist = np.abs(xg[inter] - xe[inter]) / diam
    if cost == "step":
        c = (dist[None, :] >= taus[:, None]).sum(axis=1).astype(np.float64)
    else:
        c = np.minimum(dist[None, :] / taus[:, None], 1.0).sum(axis=1)
    return (c + n_comp) / n_union


def vsd_error(T_est, T_gt, mesh, K, diameter, depth_test=None, *, hw=None,
              delta: float = VSD_DELTA, taus: Sequence[float] = VSD_TAUS,
              cost: str = "step") -> np.ndarray:
    """VSD errors (``[len(taus)]``) of ``T_est`` w.r.t. ``T_gt``.

    Args:
      T_est, T_gt: ``[4, 4]`` object->camera poses (metres).
      mesh: ``trimesh.Trimesh`` or ``(vertices, faces)`` in metres.
      K: ``[3, 3]``; diameter: metres.
      depth_test: ``[H, W]`` depth of the test image (metres, 0 = missing). ``None``: use
        the model rendered at ``T_gt`` (an unoccluded scene); then ``hw`` is required.
      hw: image size ``(H, W)`` when ``depth_test`` is None.
    """
    T_est, T_gt = _pose(T_est, "T_est"), _pose(T_gt, "T_gt")
    if depth_test is None:
        if hw is None:
            raise ValueError("hw: got None with depth_test=None, expected the image (H, W)")
    else:
        depth_test = np.asarray(depth_test)
        if depth_test.ndim != 2:
            raise ValueError(f"depth_test: got shape {depth_test.shape}, expected [H, W]")
        hw = depth_test.shape
    d_gt = render_depth(mesh, T_gt, K, hw)
    d_est = render_depth(mesh, T_est, K, hw)
    return vsd_from_depths(d_est, d_gt, d_gt if depth_test is None else depth_test, K,
                           diameter, delta=delta, taus=taus, cost=cost)


def rotation_error_rad(T_est, T_gt) -> float:
    """Geodesic rotation error (radians, [0, pi]) of two poses (or 3x3 rotations)."""
    A = np.asarray(T_est, np.float64)[..., :3, :3]
    B = np.asarray(T_gt, np.float64)[..., :3, :3]
    if A.shape != (3, 3) or B.shape != (3, 3):
        raise ValueError(f"T_est/T_gt: got shapes {np.shape(T_est)}, {np.shape(T_gt)}, "
                         "expected [4, 4] poses or [3, 3] rotations")
    M = A.T @ B
    w = np.array([M[2, 1] - M[1, 2], M[0, 2] - M[2, 0], M[1, 0] - M[0, 1]])
    return float(math.atan2(np.linalg.norm(w), np.trace(M) - 1.0))


def translation_error_m(T_est, T_gt) -> float:
    """Euclidean translation error (metres)."""
    return float(np.linalg.norm(_pose(T_est, "T_est")[:3, 3] - _pose(T_gt, "T_gt")[:3, 3]))


# ---------------------------------------------------------------- per-pair + summary
ERROR_KEYS = ("vsd", "mssd", "mspd", "mspd_640", "add", "adds", "add_0.1d", "re", "te")


def pose_errors(T_est, T_gt, model: EvalModel, K, *, depth_test=None, hw=None,
                valid: bool = True, delta: float = VSD_DELTA) -> dict:
    """All errors of one estimate.

    Args:
      T_est, T_gt: ``[4, 4]`` object->camera poses (metres).
      model: :class:`EvalModel`. K: ``[3, 3]``.
      depth_test: ``[H, W]`` test depth (metres) for VSD; ``None`` renders ``T_gt`` (then
        ``hw`` is required).
      valid: False for a failed estimate: all errors become ``inf`` (VSD 1.0).
    Returns:
      dict with ``vsd`` (list of 10 errors, one per tau), ``mssd`` (m), ``mspd`` (px),
      ``mspd_640`` (px × 640 / W), ``add``, ``adds``, ``add_0.1d`` (ADD-S if the model is
      symmetric else ADD, m), ``re`` (rad), ``te`` (m), ``diameter`` (m), ``width`` (px),
      ``valid``.
    """
    if not isinstance(model, EvalModel):
        raise ValueError(f"model: got {type(model).__name__}, expected an EvalModel")
    T_gt = _pose(T_gt, "T_gt")
    if depth_test is not None:
        depth_test = np.asarray(depth_test)
        if depth_test.ndim != 2:
            raise ValueError(f"depth_test: got shape {depth_test.shape}, expected [H, W]")
        H, W = depth_test.shape
    elif hw is not None:
        H, W = int(hw[0]), int(hw[1])
    else:
        raise ValueError("hw: got None with depth_test=None, expected the image (H, W)")
    out = {"diameter": model.diameter, "width": W, "valid": bool(valid),
           "symmetric": model.symmetric}
    if not valid:
        out.update(vsd=[1.0] * len(VSD_TAUS), mssd=math.inf, mspd=math.inf,
                   mspd_640=math.inf, add=math.inf, adds=math.inf, re=math.inf, te=math.inf)
        out["add_0.1d"] = math.inf
        return out
    T_est = _pose(T_est, "T_est")
    mesh = (model.vertices, model.faces)
    out["vsd"] = [float(e) for e in vsd_error(T_est, T_gt, mesh, K, model.diameter,
                                              depth_test, hw=(H, W), delta=delta)]
    out["mssd"] = mssd_error(T_est, T_gt, model.pts, model.syms)
    out["mspd"] = mspd_error(T_est, T_gt, K, model.pts, model.syms)
    out["mspd_640"] = out["mspd"] * 640.0 / W
    out["add"] = add_error(T_est, T_gt, model.pts)
    out["adds"] = adds_error(T_est, T_gt, model.pts)
    out["add_0.1d"] = out["adds"] if model.symmetric else out["add"]
    out["re"] = rotation_error_rad(T_est, T_gt)
    out["te"] = translation_error_m(T_est, T_gt)
    return out


def recall(errors, thresholds) -> np.ndarray:
    """Fraction of ``errors`` strictly below each threshold: ``[len(thresholds)]``.
    ``errors`` may hold ``inf`` (failures); an empty list gives zeros."""
    e = np.asarray(errors, np.float64).reshape(-1)
    th = np.asarray(thresholds, np.float64).reshape(-1)
    if np.any(np.isnan(e)):
        raise ValueError("errors: got NaN, expected finite errors or inf for failures")
    if e.size == 0:
        return np.zeros(th.size)
    return (e[None, :] < th[:, None]).mean(axis=1)


def summarize(records: Sequence[Mapping]) -> dict:
    """BOP average recalls over a list of :func:`pose_errors` dicts.

    Returns fractions in [0, 1]: ``ar_vsd`` (mean over 10 taus × 10 thresholds),
    ``ar_mssd`` (thresholds × each record's diameter), ``ar_mspd`` (on ``mspd_640``),
    ``ar`` (their mean), ``add_0.1d`` (recall of ADD(S) below 0.1 × diameter), the per-
    threshold curves ``curve_vsd`` ([10 taus][10 thresholds]), ``curve_mssd``,
    ``curve_mspd``, the mean/median rotation (deg) and translation (m) errors over valid
    estimates (``None`` when there is none), and ``count`` / ``valid_count``. An empty
    list gives zero recalls.
    """
    n = len(records)
    out = {"count": n, "valid_count": int(sum(bool(r.get("valid", True)) for r in records))}
    if n == 0:
        z = np.zeros(10)
        out.update(ar_vsd=0.0, ar_mssd=0.0, ar_mspd=0.0, ar=0.0, **{"add_0.1d": 0.0},
                   curve_vsd=np.zeros((10, 10)).tolist(), curve_mssd=z.tolist(),
                   curve_mspd=z.tolist(), re_deg_mean=None, re_deg_median=None,
                   te_m_mean=None, te_m_median=None)
        return out
    for k in ("vsd", "mssd", "mspd_640", "add_0.1d", "diameter"):
        if any(k not in r for r in records):
            raise ValueError(f"records: a record lacks the field {k!r}; expected dicts from "
                             "pose_errors")
    vsd = np.asarray([r["vsd"] for r in records], np.float64)         # [n, T]
    if vsd.ndim != 2 or vsd.shape[1] != len(VSD_TAUS):
        raise ValueError(f"records: got VSD arrays of shape {vsd.shape[1:]}, expected "
                         f"{len(VSD_TAUS)} values (one per tau)")
    diam = np.asarray([r["diameter"] for r in records], np.float64)
    curve_vsd = np.stack([recall(vsd[:, i], VSD_THRESHOLDS) for i in range(vsd.shape[1])])
    mssd_rel = np.asarray([r["mssd"] for r in records], np.float64) / diam
    curve_mssd = recall(mssd_rel, MSSD_THRESHOLDS)
    curve_mspd = recall([r["mspd_640"] for r in records], MSPD_THRESHOLDS)
    add_rel = np.asarray([r["add_0.1d"] for r in records], np.float64) / diam
    out["ar_vsd"] = float(curve_vsd.mean())
    out["ar_mssd"] = float(curve_mssd.mean())
    out["ar_mspd"] = float(curve_mspd.mean())
    out["ar"] = (out["ar_vsd"] + out["ar_mssd"] + out["ar_mspd"]) / 3.0
    out["add_0.1d"] = float(recall(add_rel, [ADD_THRESHOLD])[0])
    out["curve_vsd"] = curve_vsd.tolist()
    out["curve_mssd"] = curve_mssd.tolist()
    out["curve_mspd"] = curve_mspd.tolist()
    re = np.asarray([r["re"] for r in records if r.get("valid", True)], np.float64)
    te = np.asarray([r["te"] for r in records if r.get("valid", True)], np.float64)
    out["re_deg_mean"] = float(np.degrees(re).mean()) if re.size else None
    out["re_deg_median"] = float(np.degrees(np.median(re))) if re.size else None
    out["te_m_mean"] = float(te.mean()) if te.size else None
    out["te_m_median"] = float(np.median(te)) if te.size else None
    return out


def summarize_by(records: Sequence[Mapping], groups: Sequence, fn=None) -> dict:
    """:func:`summarize` (or ``fn``, a function of a record list) per group label (e.g. the
    pair's viewpoint bin or object id).

    Args:
      records: :func:`pose_errors` dicts. groups: one hashable label per record.
    Returns:
      ``{label: summary}`` in first-appearance order of the labels.
    """
    if len(groups) != len(records):
        raise ValueError(f"groups: got {len(groups)} labels, expected one per record "
                         f"({len(records)})")
    by: dict = {}
    for r, g in zip(records, groups):
        by.setdefault(g, []).append(r)
    fn = summarize if fn is None else fn
    return {g: fn(rs) for g, rs in by.items()}
