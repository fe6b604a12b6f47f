"""The six depth losses of SingRef6D (§3.2 and appendix "Details of Global Loss" /
"Details of Normal Consistency Loss"), as pure ``jnp`` functions (no Flax).

Every loss takes batched maps ``pred``, ``gt`` of shape ``[B, H, W]`` (metres, float) and a
boolean mask ``valid`` of the same shape, plus the image or the intrinsics where the
formula needs them, and returns a float scalar. All are jit-able (shapes are static, the
masks are data) and differentiable in ``pred``.

Masks: which pixels each loss sees
----------------------------------
* Global losses (:func:`ssi_loss`, :func:`gradient_reg_loss`, :func:`berhu_loss`,
  :func:`global_loss`) are computed over the *valid ground-truth depth* mask (``gt > 0``
  after clamping to ``[D_min, D_max]`` in the data pipeline): they supervise the whole
  scene.
* Local losses (:func:`scale_loss`, :func:`edge_loss`, :func:`normal_loss`) are computed
  over the *object* mask intersected with the valid-depth mask: the paper defines
  ``L_scale`` "within an object" and ``L_norm`` on "foreground objects" only. ``L_edge``
  (by default, ``DepthLossConfig.edge_sites = "silhouette"``) also takes the sites whose
  stencil straddles the object's outline (valid depth on both sides), the boundary the
  paper motivates it with; ``"interior"`` keeps it inside object ∧ valid.
  :func:`total_depth_loss` takes both masks and does the intersection; the individual
  functions take whichever mask they are given as ``valid`` (and :func:`edge_loss` an
  optional ``obj_mask``).

Reductions
----------
Every mean is *batch based* (as MiDaS' reference loss): the sum of the per-pixel terms over
the whole batch divided by the number of contributing pixels in the whole batch. An empty
mask gives exactly ``0`` and zero (finite) gradients. Values at masked pixels never reach
the result or its gradient (they are replaced by 0 before any arithmetic, so NaN/inf there
are harmless).

Finite differences (``L_reg``, ``L_edge``, ``L_norm``) are forward differences; a site
``(i, j)`` counts when the pixels ``(i, j)``, ``(i, j+1)`` and ``(i+1, j)`` that its stencil
touches are all inside the mask (``L_reg`` uses the x- and y-pairs separately, as MiDaS;
silhouette ``L_edge``: inside the valid mask and touching the object).

dtype: inputs are promoted to at least float32 (float64 stays float64 so that x64 gradient
checks are meaningful); the result has the promoted dtype.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp

from singref6d_jax.geometry import backproject_depth
from singref6d_jax.roi import luma

__all__ = [
    "DepthLossConfig",
    "ssi_align",
    "ssi_loss",
    "gradient_reg_loss",
    "berhu_pointwise",
    "berhu_loss",
    "global_loss",
    "scale_loss",
    "edge_loss",
    "normal_loss",
    "total_depth_loss",
]


EDGE_SITES = ("silhouette", "interior")


@dataclasses.dataclass(frozen=True)
class DepthLossConfig:
    """Weights and constants of ``L_depth = L_global + L_local`` (paper Table "Hyper-parameter
    Setting").

    Attributes:
      w_ssi: weight of ``L_ssi`` (the paper uses 1).
      w_reg: weight of the gradient-matching term ``L_reg`` (paper: 0.5).
      reg_scales: ``K`` scales of ``L_reg``, halving the resolution each time (paper: 4).
      reg_on_aligned: compute ``L_reg`` on the SSI-aligned prediction ``s * pred + t``
        (MiDaS' reference implementation does); ``False`` uses the raw prediction.
      berhu_alpha: ``alpha`` weight of the BerHu term (paper: 0.9).
      berhu_c_frac: ``c = berhu_c_frac * max |D - D_hat|`` per image (paper: 0.1).
      w_scale, eta: weight of ``L_scale`` and its ``eta`` (paper: 1.0, 0.2; ``eta`` in 1/m).
      w_edge, sigma: weight of ``L_edge`` and its ``sigma`` (paper: 0.7, 1.0; ``sigma``
        multiplies the image-gradient magnitude of the [0, 1] grey image).
      edge_sites: which finite-difference sites ``L_edge`` sees (see :func:`edge_loss`):
        ``"silhouette"`` (default, the paper's intent) every site whose stencil has valid
        depth and touches the object, so the depth step at the object's outline is
        supervised; ``"interior"`` only sites whose stencil lies inside object ∧ valid
        (the outline never contributes; the behaviour before issue #16).
      w_norm, lam: weight of ``L_norm`` (paper: 0.6) and its ``lambda`` (1/m). The paper
        does not state ``lambda``; 1.0 is our choice (mirroring ``sigma``).
    """

    w_ssi: float = 1.0
    w_reg: float = 0.5
    reg_scales: int = 4
    reg_on_aligned: bool = True
    berhu_alpha: float = 0.9
    berhu_c_frac: float = 0.1
    w_scale: float = 1.0
    eta: float = 0.2
    w_edge: float = 0.7
    sigma: float = 1.0
    w_norm: float = 0.6
    lam: float = 1.0
    edge_sites: str = "silhouette"

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "edge_sites":
                if v not in EDGE_SITES:
                    raise ValueError(f"edge_sites: got {v!r}, expected one of {EDGE_SITES}")
                continue
            if f.name == "reg_on_aligned":
                if not isinstance(v, bool):
                    raise ValueError(f"{f.name}: got {v!r}, expected a bool")
                continue
            if f.name == "reg_scales":
                if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                    raise ValueError(f"reg_scales: got {v!r}, expected an int >= 1")
                continue
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not v >= 0.0 \
                    or v == float("inf"):
                raise ValueError(f"{f.name}: got {v!r}, expected a finite number >= 0")
        if self.berhu_c_frac <= 0.0:
            raise ValueError(f"berhu_c_frac: got {self.berhu_c_frac!r}, expected > 0")


# ----------------------------------------------------------------------------- helpers


def _float_dtype(*xs):
    dt = jnp.result_type(*[x.dtype for x in xs])
    if not jnp.issubdtype(dt, jnp.floating):
        dt = jnp.float32
    return jnp.promote_types(dt, jnp.float32)


def _as_map(x: Any, name: str, like_shape=None) -> jax.Array:
    x = jnp.asarray(x)
    if like_shape is None:
        if x.ndim != 3:
            raise ValueError(f"{name}: got shape {x.shape}, expected [B, H, W]")
    elif x.shape != tuple(like_shape):
        raise ValueError(f"{name}: got shape {x.shape}, expected {tuple(like_shape)} "
                         "(the shape of pred)")
    if not (jnp.issubdtype(x.dtype, jnp.floating) or jnp.issubdtype(x.dtype, jnp.integer)
            or x.dtype == jnp.bool_):
        raise ValueError(f"{name}: got dtype {x.dtype}, expected a real numeric dtype")
    return x


def _prepare(pred, gt, valid):
    """Validate ``[B, H, W]`` maps; return ``(p, g, m)`` with ``p, g`` zeroed outside ``m``."""
    pred = _as_map(pred, "pred")
    if not jnp.issubdtype(pred.dtype, jnp.floating):
        raise ValueError(f"pred: got dtype {pred.dtype}, expected a floating dtype")
    gt = _as_map(gt, "gt", pred.shape)
    valid = _as_map(valid, "valid", pred.shape)
    m = valid.astype(bool) if valid.dtype == jnp.bool_ else valid != 0
    dt = _float_dtype(pred, gt)
    p = jnp.where(m, pred.astype(dt), 0)
    g = jnp.where(m, gt.astype(dt), 0)
    return p, g, m


def _safe_div(num, den):
    """``num / den`` where ``den > 0``, else 0 (finite gradients on both branches)."""
    ok = den > 0
    return jnp.where(ok, num / jnp.where(ok, den, 1), 0)


def _masked_mean(x, m):
    """Batch-based masked mean; 0 on an empty mask."""
    m = m.astype(x.dtype)
    return _safe_div(jnp.sum(jnp.where(m > 0, x, 0)), jnp.sum(m))


def _safe_sqrt(x):
    ok = x > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1)), 0)


def _stencil_mask(m):
    """``[B, H-1, W-1]`` sites whose forward-difference stencil lies inside ``m``."""
    return m[:, :-1, :-1] & m[:, :-1, 1:] & m[:, 1:, :-1]


def _fwd_diff(x):
    """Forward differences on the ``[H-1, W-1]`` site grid: ``(d/du, d/dv)``."""
    dx = x[:, :-1, 1:] - x[:, :-1, :-1]
    dy = x[:, 1:, :-1] - x[:, :-1, :-1]
    return dx, dy


# ----------------------------------------------------------------------------- global


def ssi_align(pred, gt, valid):
    """Closed-form per-image least-squares scale and shift.

    Solves ``(s, t) = argmin sum_valid (s * pred + t - gt)^2`` for each image. This is the
    paper's ``g = (sum D_hat D_hat^T)^-1 (sum D_hat D)`` with ``D_hat = [pred, 1]``,
    evaluated in the numerically stable centred form ``s = cov(pred, gt) / var(pred)``,
    ``t = mean(gt) - s * mean(pred)``. When the normal matrix is singular (fewer than two
    valid pixels, or a constant prediction on the mask) the minimum-norm-in-``s`` solution
    ``s = 0, t = mean(gt)`` is used (0 on an empty mask).

    Args:
      pred, gt: ``[B, H, W]`` prediction and ground truth.
      valid: ``[B, H, W]`` bool mask.
    Returns:
      ``(s, t)``, each ``[B]``.
    """
    p, g, m = _prepare(pred, gt, valid)
    return _ssi_align(p, g, m)


def _ssi_align(p, g, m):
    mf = m.astype(p.dtype)
    n = jnp.sum(mf, axis=(1, 2))
    pm = _safe_div(jnp.sum(p, axis=(1, 2)), n)
    gm = _safe_div(jnp.sum(g, axis=(1, 2)), n)
    dp = (p - pm[:, None, None]) * mf
    dg = (g - gm[:, None, None]) * mf
    var = jnp.sum(dp * dp, axis=(1, 2))
    cov = jnp.sum(dp * dg, axis=(1, 2))
    # singular normal matrix: relative spread of pred below float resolution
    eps = jnp.finfo(p.dtype).eps
    thresh = n * (eps * 4.0) ** 2 * (pm * pm) + jnp.finfo(p.dtype).tiny * 1e6
    ok = var > thresh
    s = jnp.where(ok, cov / jnp.where(ok, var, 1), 0)
    t = gm - s * pm
    return s, t


def ssi_loss(pred, gt, valid):
    """Scale-and-shift-invariant MSE loss (MiDaS, paper eq. ``L_ssi``).

    ``L_ssi = 1 / (2 M) * sum_valid (s * pred + t - gt)^2`` with ``(s, t)`` from
    :func:`ssi_align` per image (differentiable, not stopped). Reading of the paper's
    ``1/(2 H W)``: the paper sums over all ``H W`` pixels; with a validity mask we sum over
    the valid pixels only and normalise by their count ``M`` (summed over the batch,
    MiDaS' batch-based reduction), keeping the factor 1/2.

    Args:
      pred, gt: ``[B, H, W]`` metres; valid: ``[B, H, W]`` bool (valid GT depth).
    Returns:
      scalar ``>= 0``; 0 on an empty mask.
    """
    p, g, m = _prepare(pred, gt, valid)
    return _ssi_from(p, g, m)[0]


def _ssi_from(p, g, m):
    s, t = _ssi_align(p, g, m)
    aligned = jnp.where(m, s[:, None, None] * p + t[:, None, None], 0)
    r = aligned - g
    loss = 0.5 * _masked_mean(r * r, m)
    return loss, aligned


def gradient_reg_loss(pred, gt, valid, *, scales: int = 4):
    """Multi-scale gradient matching (MiDaS), the paper's ``L_reg``.

    With ``R = pred - gt`` and ``R^k``, ``m^k`` the maps subsampled with stride ``2^k``
    (``k = 0..scales-1``, halving the resolution at each scale, as MiDaS)::

        L_reg = sum_k  sum_sites (|d/du R^k| m^k_u + |d/dv R^k| m^k_v) / M_k

    where ``m^k_u`` (``m^k_v``) is 1 when both pixels of the horizontal (vertical) pair are
    valid and ``M_k`` the number of valid pixels at scale ``k`` over the batch (MiDaS
    normalises each scale by its own pixel count; the paper writes a single ``1/M``).
    Invariant to adding a constant to ``pred``.

    Args:
      pred, gt: ``[B, H, W]``; valid: ``[B, H, W]`` bool.
      scales: ``K >= 1`` (static).
    Returns:
      scalar ``>= 0``.
    """
    if not isinstance(scales, int) or isinstance(scales, bool) or scales < 1:
        raise ValueError(f"scales: got {scales!r}, expected an int >= 1")
    p, g, m = _prepare(pred, gt, valid)
    return _grad_reg_from(p, g, m, scales)


def _grad_reg_from(p, g, m, scales):
    total = jnp.zeros((), p.dtype)
    r = jnp.where(m, p - g, 0)
    for k in range(scales):
        step = 2 ** k
        rk = r[:, ::step, ::step]
        mk = m[:, ::step, ::step]
        mx = mk[:, :, 1:] & mk[:, :, :-1]
        my = mk[:, 1:, :] & mk[:, :-1, :]
        gx = jnp.where(mx, jnp.abs(rk[:, :, 1:] - rk[:, :, :-1]), 0)
        gy = jnp.where(my, jnp.abs(rk[:, 1:, :] - rk[:, :-1, :]), 0)
        num = jnp.sum(gx) + jnp.sum(gy)
        total = total + _safe_div(num, jnp.sum(mk.astype(p.dtype)))
    return total


def berhu_pointwise(err, c):
    """Reverse Huber of an error ``err`` with threshold ``c`` (broadcastable, ``c >= 0``).

    ``|e|`` if ``|e| <= c`` else ``(e^2 + c^2) / (2 c)``; continuous (value ``c``) and with
    continuous slope (1) at ``|e| = c``. ``c = 0`` degenerates to ``|e|`` (the case when the
    whole image has zero error, the only way ``c = 0`` arises in :func:`berhu_loss`).
    """
    err = jnp.asarray(err)
    c = jnp.asarray(c, err.dtype)
    a = jnp.abs(err)
    pos = c > 0
    c_safe = jnp.where(pos, c, 1)
    quad = (a * a + c * c) / (2 * c_safe)
    return jnp.where((a <= c) | ~pos, a, quad)


def berhu_loss(pred, gt, valid, *, c_frac: float = 0.1):
    """BerHu (Laina et al. 2016) masked mean; ``c = c_frac * max_valid |gt - pred|`` per image,
    under ``stop_gradient`` (the threshold is a statistic, not optimised).

    Args:
      pred, gt: ``[B, H, W]``; valid: ``[B, H, W]`` bool. c_frac: static, > 0.
    Returns:
      scalar ``>= 0``.
    """
    if not c_frac > 0:
        raise ValueError(f"c_frac: got {c_frac!r}, expected > 0")
    p, g, m = _prepare(pred, gt, valid)
    return _berhu_from(p, g, m, c_frac)


def _berhu_from(p, g, m, c_frac):
    e = jnp.where(m, g - p, 0)
    c = c_frac * jnp.max(jnp.abs(e), axis=(1, 2))
    c = jax.lax.stop_gradient(c)
    return _masked_mean(berhu_pointwise(e, c[:, None, None]), m)


def global_loss(pred, gt, valid, *, w_ssi: float = 1.0, w_reg: float = 0.5,
                reg_scales: int = 4, reg_on_aligned: bool = True,
                berhu_alpha: float = 0.9, berhu_c_frac: float = 0.1,
                return_parts: bool = False):
    """``L_global = w_ssi L_ssi + w_reg L_reg + alpha BerHu(D, D_hat)`` over the valid mask.

    ``L_reg`` is computed on the SSI-aligned prediction when ``reg_on_aligned`` (MiDaS);
    BerHu is computed on the raw (metric) prediction.

    Returns:
      the scalar, or ``(scalar, {"ssi", "reg", "berhu"})`` when ``return_parts``.
    """
    cfg = DepthLossConfig(w_ssi=w_ssi, w_reg=w_reg, reg_scales=reg_scales,
                          reg_on_aligned=reg_on_aligned, berhu_alpha=berhu_alpha,
                          berhu_c_frac=berhu_c_frac)
    p, g, m = _prepare(pred, gt, valid)
    total, parts = _global_from(p, g, m, cfg)
    return (total, parts) if return_parts else total


def _global_from(p, g, m, cfg: DepthLossConfig):
    ssi, aligned = _ssi_from(p, g, m)
    reg_in = aligned if cfg.reg_on_aligned else p
    reg = _grad_reg_from(reg_in, g, m, cfg.reg_scales)
    bh = _berhu_from(p, g, m, cfg.berhu_c_frac)
    total = cfg.w_ssi * ssi + cfg.w_reg * reg + cfg.berhu_alpha * bh
    return total, {"ssi": ssi, "reg": reg, "berhu": bh}


# ----------------------------------------------------------------------------- local


def scale_loss(pred, gt, valid, *, eta: float = 0.2):
    """Scale alignment loss ``L_scale = 1/M sum_mask (e^2 / (1 + eta |e|))``, ``e = pred - gt``.

    ``~ e^2`` for ``|e| << 1/eta``, ``~ |e| / eta`` (linear) for ``|e| >> 1/eta``.

    Args:
      pred, gt: ``[B, H, W]`` metres; valid: ``[B, H, W]`` bool (object ∧ valid depth).
      eta: static, ``>= 0`` (1/m).
    """
    if not eta >= 0:
        raise ValueError(f"eta: got {eta!r}, expected >= 0")
    p, g, m = _prepare(pred, gt, valid)
    return _scale_from(p, g, m, eta)


def _scale_from(p, g, m, eta):
    e = p - g
    return _masked_mean(e * e / (1 + eta * jnp.abs(e)), m)


def _grey(image, shape, dtype):
    image = jnp.asarray(image)
    B, H, W = shape
    if image.ndim == 4:
        if image.shape[:3] != (B, H, W):
            raise ValueError(f"image: got shape {image.shape}, expected [B, H, W, C] with "
                             f"[B, H, W] = {list(shape)}")
    elif image.ndim == 3:
        if image.shape != (B, H, W):
            raise ValueError(f"image: got shape {image.shape}, expected [B, H, W] = "
                             f"{list(shape)} or [B, H, W, C]")
    else:
        raise ValueError(f"image: got shape {image.shape}, expected [B, H, W, C] or [B, H, W]")
    if image.dtype == jnp.uint8:
        img = image.astype(dtype) / 255.0
    elif jnp.issubdtype(image.dtype, jnp.floating):
        img = image.astype(dtype)
    else:
        raise ValueError(f"image: got dtype {image.dtype}, expected uint8 (0..255) or "
                         "float (0..1)")
    if img.ndim == 4:
        if img.shape[-1] == 3:
            img = luma(img)
        elif img.shape[-1] == 1:
            img = img[..., 0]
        else:
            raise ValueError(f"image: got {img.shape[-1]} channels, expected 3 (RGB) or 1")
    return jax.lax.stop_gradient(img)


def edge_loss(pred, gt, valid, image, *, sigma: float = 1.0, obj_mask=None):
    """Edge-emphasised loss ``L_edge = 1/M sum exp(-sigma ||grad I||) ||grad pred - grad gt||^2``.

    ``grad`` is the forward difference (``d/du``, ``d/dv``) per pixel, ``||grad I||`` the
    Euclidean gradient magnitude of the grey image (BT.601 luma of an RGB ``image`` in
    ``[0, 1]``, as everywhere in the package; uint8 images are divided by 255). Invariant to
    adding a constant to ``pred``.

    Sites: a site ``(i, j)`` uses the pixels ``(i, j)``, ``(i, j+1)``, ``(i+1, j)``, which
    must all be in ``valid``. Without ``obj_mask`` that is all (``valid`` is then the
    region, e.g. object ∧ valid depth). With ``obj_mask`` the site must also touch the
    object (at least one of its pixels in ``obj_mask``): the object's interior *and its
    silhouette*, where the stencil straddles the outline and ``grad gt`` is the depth step
    from the object to what lies behind it.

    Why the silhouette (``DepthLossConfig.edge_sites = "silhouette"``, the default of
    :func:`total_depth_loss`): the paper motivates ``L_edge`` with the object's boundaries
    ("the geometry of the shape is predominantly determined by its edges ... the boundaries
    exhibit pronounced discontinuities", §3.2), which a stencil confined to the object mask
    never sees. The image weight ``exp(-sigma ||grad I||)`` is lower at a textured outline
    (>= 0.24 for ``sigma = 1``), which lets the depth step be sharp there; it does not
    remove the outline. Measured on the synthetic training set
    (``synthetic_depth_dataset("train", n_scenes=5, frames_per_scene=2)``, 8 frames of
    480x640, object 7 % of the pixels, all depth valid; rendered depth as gt):

    ==========================  ===================  ===================
    (8 frames)                  ``"interior"``       ``"silhouette"``
    ==========================  ===================  ===================
    sites ``M``                 169 373              174 497 (+3 %)
    outline pairs supervised    0 of 5 996           5 996 of 5 996
    L_edge, exact prediction    0                    0
    L_edge, gt blurred 2 px     1.2e-4               2.1e-3 (17x)
    share of its gradient on    45 %                 91 %
    the 1-px outline band
    L_edge, 1.05 * gt           6.1e-9               6.8e-6 (1100x)
    L_edge, gt + 1 cm noise     3.70e-4              3.69e-4
    ==========================  ===================  ===================

    A smeared or mis-scaled silhouette (the failure the paper shows for DAv2) is nearly
    invisible to the interior variant; pixel noise on the surface is seen alike by both.

    Args:
      pred, gt: ``[B, H, W]`` metres; valid: ``[B, H, W]`` bool (valid depth; object ∧
        valid depth when ``obj_mask`` is None).
      image: ``[B, H, W, C]`` or ``[B, H, W]``, float in [0, 1] or uint8.
      sigma: static, ``>= 0``.
      obj_mask: optional ``[B, H, W]`` bool object mask (silhouette sites, above).
    """
    if not sigma >= 0:
        raise ValueError(f"sigma: got {sigma!r}, expected >= 0")
    p, g, m = _prepare(pred, gt, valid)
    img = _grey(image, p.shape, p.dtype)
    if obj_mask is None:
        sites = _stencil_mask(m)
    else:
        obj = _as_map(obj_mask, "obj_mask", p.shape)
        sites = _stencil_mask(m) & _touches(obj.astype(bool) if obj.dtype == jnp.bool_
                                            else obj != 0)
    return _edge_from(p, g, sites, img, sigma)


def _touches(mo):
    """``[B, H-1, W-1]`` sites with at least one stencil pixel in ``mo``."""
    return mo[:, :-1, :-1] | mo[:, :-1, 1:] | mo[:, 1:, :-1]


def _edge_from(p, g, sites, img, sigma):
    ix, iy = _fwd_diff(img)
    w = jnp.exp(-sigma * _safe_sqrt(ix * ix + iy * iy))
    ex, ey = _fwd_diff(p - g)
    return _masked_mean(w * (ex * ex + ey * ey), sites)


def _check_K(K, B, dtype):
    K = jnp.asarray(K)
    if K.shape == (3, 3):
        K = jnp.broadcast_to(K, (B, 3, 3))
    elif K.shape != (B, 3, 3):
        raise ValueError(f"K: got shape {K.shape}, expected [3, 3] or [B, 3, 3] with B = {B}")
    if not jnp.issubdtype(K.dtype, jnp.floating):
        raise ValueError(f"K: got dtype {K.dtype}, expected a floating dtype")
    return K


def _normals(depth, rays):
    """Un-normalised normals ``n = P_u x P_v`` on the ``[H-1, W-1]`` grid of ``[B, H, W]``
    depth, with ``|P_u|^2 |P_v|^2`` (the scale of ``|n|^2``) for the degeneracy test."""
    P = depth[..., None] * rays
    Pu = P[:, :-1, 1:] - P[:, :-1, :-1]
    Pv = P[:, 1:, :-1] - P[:, :-1, :-1]
    return jnp.cross(Pu, Pv), jnp.sum(Pu * Pu, -1) * jnp.sum(Pv * Pv, -1)


#: A normal ``n = P_u x P_v`` is degenerate when ``|n| <= NORMAL_SIN_MIN * |P_u| |P_v|``,
#: i.e. the sine of the angle between ``P_u`` and ``P_v`` is below ``NORMAL_SIN_MIN``.
#: ``1e-3`` (0.06 degrees) is ~8000 float32 epsilons, far above the rounding residual of
#: ``jnp.cross`` for parallel ``P_u``, ``P_v`` (a few eps: ~1e-10 m^2 in float32, ~1e-17
#: in float64 where the prediction is exactly 0 at both neighbours), and far below the
#: sine of any surface the camera sees at more than ~0.1 degree from grazing. Being a
#: ratio, the test does not change when the depth is multiplied by any ``k > 0``.
NORMAL_SIN_MIN = 1e-3


def _nondegenerate(n, scale2, dtype):
    """``|n|^2 > NORMAL_SIN_MIN^2 |P_u|^2 |P_v|^2``, and ``|n|^2`` above an absolute floor
    (``1e6`` times the smallest normal float) so that ``1 / |n|`` stays finite."""
    sq = jnp.sum(n * n, -1)
    ok = (sq > (NORMAL_SIN_MIN ** 2) * scale2) & (sq > jnp.finfo(dtype).tiny * 1e6)
    return sq, ok


def normal_loss(pred, gt, valid, K, *, lam: float = 1.0):
    """Normal consistency ``L_norm = 1/M sum_fg exp(-lam ||grad gt||) (1 - cos(n_pred, n_gt))``.

    Points ``P = d * K^-1 [u, v, 1]`` (camera frame, metres, via
    :func:`singref6d_jax.geometry.backproject_depth`), ``P_u = P[v, u+1] - P[v, u]``,
    ``P_v = P[v+1, u] - P[v, u]`` and ``n = P_u x P_v`` for pred and gt. The weight uses
    the forward-difference magnitude of the ground-truth depth (metres per pixel) and
    carries no gradient. Sites whose stencil leaves the mask, or where either normal is
    degenerate, are dropped: degenerate means ``|n| <= NORMAL_SIN_MIN |P_u| |P_v|``
    (``P_u``, ``P_v`` parallel to within 1e-3 rad, e.g. a prediction of exactly 0 at both
    neighbours, where ``1 - cos`` would be rounding noise with a gradient ~1e13), a
    scale-free test, plus an absolute floor ``|n|^2 > 1e6 * finfo.tiny`` (reached only for
    ``|P_u| |P_v| < ~1e-13 m^2`` in float32). So every kept site has a bounded gradient and
    the loss is invariant to ``pred -> k * pred`` (``k > 0``), and, with ``lam = 0``, to
    ``(pred, gt) -> (k * pred, k * gt)``.

    Args:
      pred, gt: ``[B, H, W]`` metres; valid: ``[B, H, W]`` bool (object ∧ valid depth).
      K: ``[B, 3, 3]`` or ``[3, 3]`` intrinsics of the maps' pixel grid.
      lam: static, ``>= 0`` (1/m).
    """
    if not lam >= 0:
        raise ValueError(f"lam: got {lam!r}, expected >= 0")
    p, g, m = _prepare(pred, gt, valid)
    K = _check_K(K, p.shape[0], p.dtype)
    return _normal_from(p, g, m, K, lam)


def _normal_from(p, g, m, K, lam):
    B, H, W = p.shape
    # back-projection is linear in depth: P = d * ray(u, v); the rays are constants
    rays = backproject_depth(jnp.ones((B, H, W), jnp.float32), K).astype(p.dtype)
    n_p, s_p = _normals(p, rays)
    n_g, s_g = _normals(g, rays)
    sq_p, ok_p = _nondegenerate(n_p, s_p, p.dtype)
    sq_g, ok_g = _nondegenerate(n_g, s_g, p.dtype)
    site = _stencil_mask(m) & ok_p & ok_g
    # |n| > 1e3 sqrt(tiny) on kept sites: the product of the norms cannot underflow
    norm = jnp.sqrt(jnp.where(site, sq_p, 1)) * jnp.sqrt(jnp.where(site, sq_g, 1))
    cos = jnp.where(site, jnp.sum(n_p * n_g, -1) / norm, 1)
    gx, gy = _fwd_diff(g)
    w = jnp.exp(-lam * _safe_sqrt(gx * gx + gy * gy))
    return _masked_mean(w * (1 - cos), site)


# ----------------------------------------------------------------------------- total


def total_depth_loss(pred, gt, valid, obj_mask, image, K,
                     cfg: DepthLossConfig = DepthLossConfig()):
    """``L_depth = L_global + L_local`` with the paper's weights (see :class:`DepthLossConfig`).

    ``L_global = w_ssi L_ssi + w_reg L_reg + alpha BerHu`` over ``valid`` and
    ``L_local = w_scale L_scale + w_edge L_edge + w_norm L_norm`` over
    ``valid & obj_mask`` (``obj_mask=None``: over ``valid``), except that ``L_edge`` with
    ``cfg.edge_sites = "silhouette"`` (default) also counts the sites straddling the
    object's outline (stencil in ``valid``, touching ``obj_mask``; :func:`edge_loss`).

    Args:
      pred, gt: ``[B, H, W]`` metres. valid: ``[B, H, W]`` bool valid GT depth.
      obj_mask: ``[B, H, W]`` bool object mask or ``None``.
      image: ``[B, H, W, C]`` / ``[B, H, W]`` float [0, 1] or uint8 (for ``L_edge``).
      K: ``[B, 3, 3]`` or ``[3, 3]`` intrinsics (for ``L_norm``).
      cfg: static :class:`DepthLossConfig`.
    Returns:
      ``(total, parts)``: scalar and a dict with the unweighted ``ssi``, ``reg``, ``berhu``,
      ``global``, ``scale``, ``edge``, ``norm``, ``local`` (weighted sums for the last two
      aggregates) for logging.
    """
    if not isinstance(cfg, DepthLossConfig):
        raise ValueError(f"cfg: got {type(cfg).__name__}, expected DepthLossConfig")
    p, g, m = _prepare(pred, gt, valid)
    if obj_mask is None:
        mo = m
    else:
        obj = _as_map(obj_mask, "obj_mask", p.shape)
        mo = m & (obj.astype(bool) if obj.dtype == jnp.bool_ else obj != 0)
    img = _grey(image, p.shape, p.dtype)
    K = _check_K(K, p.shape[0], p.dtype)
    glob, parts = _global_from(p, g, m, cfg)
    pl = jnp.where(mo, p, 0)
    gl = jnp.where(mo, g, 0)
    sc = _scale_from(pl, gl, mo, cfg.eta)
    if cfg.edge_sites == "silhouette":   # stencil in valid, touching the object
        ed = _edge_from(p, g, _stencil_mask(m) & _touches(mo), img, cfg.sigma)
    else:                                # stencil inside object ∧ valid
        ed = _edge_from(pl, gl, _stencil_mask(mo), img, cfg.sigma)
    nm = _normal_from(pl, gl, mo, K, cfg.lam)
    local = cfg.w_scale * sc + cfg.w_edge * ed + cfg.w_norm * nm
    parts = dict(parts, scale=sc, edge=ed, norm=nm)
    parts["global"] = glob
    parts["local"] = local
    return glob + local, parts
