"""Classical baseline matcher (the paper's SIFT rows): OpenCV SIFT, Lowe ratio test and a
mutual-nearest-neighbour check, restricted to the object masks, emitting the padded
:class:`~singref6d_jax.matching.padded.Matches` format every matcher shares.

With ``SiftConfig.affine_tilt > 0`` the keypoints are those of ASIFT (Morel & Yu, "ASIFT: A
New Framework for Fully Affine Invariant Image Comparison", SIAM J. Imaging Sci. 2009;
OpenCV's ``AffineFeature`` around the same SIFT): each image is also described under
simulated camera tilts, so surfaces seen at a grazing angle in one view and frontally in
the other still match. Plain SIFT finds few matches beyond a 45-60 degree viewpoint gap.

Host-side (OpenCV); not traceable by ``jit``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from singref6d_jax.matching.padded import Matches, pad_matches

__all__ = ["SiftConfig", "sift_match", "sift_match_batch"]


@dataclass(frozen=True)
class SiftConfig:
    """num_slots: static match capacity. ratio: Lowe ratio threshold. mutual: keep only
    mutual nearest neighbours. nfeatures: SIFT keypoint budget per image (0 = no cap).
    contrast_threshold: OpenCV's SIFT contrast threshold (lower finds more keypoints in
    low-texture or dark crops).
    affine_tilt: 0 (plain SIFT) or the largest simulated tilt of ASIFT (``AffineFeature``'s
      ``maxTilt``: tilts 1, √2, 2, ... up to it, each at rotations 72° / tilt apart; 4 covers
      surfaces up to about 75° from frontal); ``nfeatures`` then caps each simulated view.
      Detections of one point in several simulated views are merged: one match per query
      pixel and per reference pixel (rounded), the best ratio margin kept."""
    num_slots: int = 2048
    ratio: float = 0.8
    mutual: bool = True
    nfeatures: int = 4000
    contrast_threshold: float = 0.02
    affine_tilt: int = 0

    def __post_init__(self):
        if self.num_slots < 1:
            raise ValueError(f"num_slots: got {self.num_slots}, expected >= 1")
        if not 0 < self.ratio <= 1:
            raise ValueError(f"ratio: got {self.ratio}, expected in (0, 1]")
        if isinstance(self.affine_tilt, bool) or not isinstance(self.affine_tilt, int) \
                or self.affine_tilt < 0:
            raise ValueError(f"affine_tilt: got {self.affine_tilt!r}, expected an int: 0 (plain "
                             "SIFT) or >= 1 (ASIFT's largest simulated tilt)")


def _gray_u8(img: np.ndarray, name: str) -> np.ndarray:
    img = np.asarray(img)
    if img.dtype != np.uint8:
        raise ValueError(f"{name}: got dtype {img.dtype}, expected uint8 RGB [H, W, 3] or gray [H, W]")
    if img.ndim == 3 and img.shape[-1] == 3:
        return cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if img.ndim == 2:
        return img
    raise ValueError(f"{name}: got shape {img.shape}, expected [H, W, 3] RGB or [H, W] gray")


def _mask_u8(mask, shape, name: str):
    if mask is None:
        return None
    mask = np.asarray(mask)
    if mask.shape != shape:
        raise ValueError(f"{name}: got shape {mask.shape}, expected {shape} (the image's H, W)")
    return (mask.astype(bool).astype(np.uint8)) * 255


def sift_match(image0: np.ndarray, image1: np.ndarray, mask0=None, mask1=None,
               cfg: SiftConfig = SiftConfig()) -> Matches:
    """Match ``image0`` (query) to ``image1`` (reference).

    Args:
      image0, image1: uint8 ``[H, W, 3]`` RGB or ``[H, W]`` gray (sizes may differ).
      mask0, mask1: optional bool ``[H, W]`` object masks; keypoints are detected only
        inside them, so every match lies inside both masks.
    Returns:
      :class:`Matches` with ``cfg.num_slots`` slots; ``kpts`` are ``(u, v)`` pixels,
      ``score = 1 - d1/d2`` (Lowe ratio margin, in ``(0, 1]``).
    """
    g0, g1 = _gray_u8(image0, "image0"), _gray_u8(image1, "image1")
    m0, m1 = _mask_u8(mask0, g0.shape, "mask0"), _mask_u8(mask1, g1.shape, "mask1")
    sift = cv2.SIFT_create(nfeatures=cfg.nfeatures, contrastThreshold=cfg.contrast_threshold)
    if cfg.affine_tilt:
        sift = cv2.AffineFeature_create(sift, maxTilt=cfg.affine_tilt)
    kp0, d0 = sift.detectAndCompute(g0, m0)
    kp1, d1 = sift.detectAndCompute(g1, m1)
    if cfg.affine_tilt:
        # keypoints mapped back from a simulated view can land a pixel outside the mask
        kp0, d0 = _inside(kp0, d0, m0)
        kp1, d1 = _inside(kp1, d1, m1)
    empty = (np.zeros((0, 2)), np.zeros((0, 2)), np.zeros((0,)))
    if d0 is None or d1 is None or len(kp0) < 2 or len(kp1) < 2:
        return pad_matches(*empty, cfg.num_slots)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    fwd = bf.knnMatch(d0, d1, k=2)
    pairs = []
    for m in fwd:
        if len(m) == 2 and m[0].distance < cfg.ratio * m[1].distance:
            pairs.append((m[0].queryIdx, m[0].trainIdx, 1.0 - m[0].distance / max(m[1].distance, 1e-12)))
    if cfg.mutual and pairs:
        back = bf.match(d1, d0)
        best_back = {b.queryIdx: b.trainIdx for b in back}
        pairs = [p for p in pairs if best_back.get(p[1]) == p[0]]
    if not pairs:
        return pad_matches(*empty, cfg.num_slots)
    i0 = np.array([p[0] for p in pairs])
    i1 = np.array([p[1] for p in pairs])
    sc = np.array([p[2] for p in pairs], np.float32)
    k0 = np.array([kp0[i].pt for i in i0], np.float32)
    k1 = np.array([kp1[i].pt for i in i1], np.float32)
    if cfg.affine_tilt:
        k0, k1, sc = _merge_duplicates(k0, k1, sc)
    return pad_matches(k0, k1, sc, cfg.num_slots)


def _inside(kp, desc, mask):
    """The keypoints (and descriptor rows) at a nonzero pixel of ``mask`` (all if None)."""
    if mask is None or desc is None or not len(kp):
        return kp, desc
    h, w = mask.shape
    uv = np.round(np.array([k.pt for k in kp])).astype(np.int64)
    ok = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    ok[ok] = mask[uv[ok, 1], uv[ok, 0]] > 0
    idx = np.flatnonzero(ok)
    return [kp[i] for i in idx], desc[idx]


def _merge_duplicates(k0, k1, sc):
    """One match per rounded query pixel and per rounded reference pixel (the best score):
    ASIFT detects a point once per simulated view it survives in."""
    order = np.argsort(-sc, kind="stable")
    keep = order
    for k in (k0, k1):
        _, first = np.unique(np.round(k[keep]).astype(np.int64), axis=0, return_index=True)
        keep = keep[np.sort(first)]
    keep = np.sort(keep)
    return k0[keep], k1[keep], sc[keep]


def sift_match_batch(images0, images1, masks0=None, masks1=None,
                     cfg: SiftConfig = SiftConfig()) -> Matches:
    """:func:`sift_match` over a leading batch axis; returns ``[B, num_slots, ...]``."""
    import jax.numpy as jnp

    B = len(images0)
    if len(images1) != B:
        raise ValueError(f"images1: got batch {len(images1)}, expected {B} (batch of images0)")
    outs = [sift_match(images0[b], images1[b], None if masks0 is None else masks0[b],
                       None if masks1 is None else masks1[b], cfg) for b in range(B)]
    return Matches(*[jnp.stack([getattr(o, f) for o in outs]) for f in Matches._fields])
