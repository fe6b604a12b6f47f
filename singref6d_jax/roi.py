"""Object ROI crops with static output size (jit-able, batched with ``vmap``).

The paper matches inside ROI crops of the object resized to 256x256. A crop here is a
square box around the mask's bounding box (enlarged by ``margin``), resampled to
``out_hw``; the intrinsics are adjusted so that the crop is a proper pinhole image
(:func:`singref6d_jax.geometry.crop_intrinsics`): back-projecting crop pixels with the crop
``K`` gives the same camera-frame points as the full image.

The two pixel helpers every image stage shares live here too: :func:`sample_nearest`
(crops, depth at matches, the verifier, the match-mask test; :func:`nearest_pixels` and
:func:`take_nearest` when several images are read at the same points) and :func:`luma`
(the grey image LoFTR and the photometric check see).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from singref6d_jax.geometry import crop_intrinsics

__all__ = ["Crop", "mask_box", "crop_view", "uncrop_points", "nearest_pixels", "take_nearest",
           "sample_nearest", "luma"]


class Crop(NamedTuple):
    """rgb ``[h, w, 3]`` float32 in [0, 255]; mask ``[h, w]`` bool; depth ``[h, w]`` (or
    None); K ``[3, 3]``; box ``[4]`` (x0, y0, x1, y1) in source pixels; valid: the source
    mask was non-empty."""
    rgb: jax.Array
    mask: jax.Array
    depth: jax.Array | None
    K: jax.Array
    box: jax.Array
    valid: jax.Array


def mask_box(mask: jax.Array, margin: float = 0.1, square: bool = True):
    """Square box (x0, y0, x1, y1) around the True pixels of ``mask`` ``[H, W]``.

    Edges are continuous coordinates (pixel ``j`` spans ``[j - 0.5, j + 0.5]``); the box is
    enlarged by ``margin`` of its side on each side and may extend past the image (those
    crop pixels read as zeros). An empty mask gives the whole image and ``valid=False``.
    """
    H, W = mask.shape
    rows = jnp.any(mask, axis=1)
    cols = jnp.any(mask, axis=0)
    valid = jnp.any(rows)
    r = jnp.arange(H, dtype=jnp.float32)
    c = jnp.arange(W, dtype=jnp.float32)
    y0 = jnp.min(jnp.where(rows, r, H)) - 0.5
    y1 = jnp.max(jnp.where(rows, r, -1)) + 0.5
    x0 = jnp.min(jnp.where(cols, c, W)) - 0.5
    x1 = jnp.max(jnp.where(cols, c, -1)) + 0.5
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    w, h = x1 - x0, y1 - y0
    if square:
        w = h = jnp.maximum(w, h)
    w, h = w * (1 + 2 * margin), h * (1 + 2 * margin)
    box = jnp.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2])
    full = jnp.array([-0.5, -0.5, W - 0.5, H - 0.5], jnp.float32)
    return jnp.where(valid, box, full), valid


def _grid(box, out_hw):
    h, w = out_hw
    x0, y0, x1, y1 = box[0], box[1], box[2], box[3]
    # centre of crop pixel k -> source coordinate (pixel centres at integers)
    u = x0 + (jnp.arange(w, dtype=jnp.float32) + 0.5) * (x1 - x0) / w
    v = y0 + (jnp.arange(h, dtype=jnp.float32) + 0.5) * (y1 - y0) / h
    vv, uu = jnp.meshgrid(v, u, indexing="ij")
    return uu, vv


def _sample_bilinear(img, uu, vv):
    coords = [vv.ravel(), uu.ravel()]
    out = [jax.scipy.ndimage.map_coordinates(img[..., ch], coords, order=1, mode="constant",
                                             cval=0.0) for ch in range(img.shape[-1])]
    return jnp.stack(out, -1).reshape(uu.shape + (img.shape[-1],))


def _nearest_int(x):
    """``x`` rounded half to even, as int32 (integers pass through)."""
    x = jnp.asarray(x)
    if jnp.issubdtype(x.dtype, jnp.floating):
        x = jax.lax.round(x, jax.lax.RoundingMethod.TO_NEAREST_EVEN)
    return x.astype(jnp.int32)


def nearest_pixels(hw, uu, vv):
    """The nearest pixels of an ``hw`` = ``(H, W)`` image at source coordinates ``uu``,
    ``vv`` (any equal shapes; pixel centres at integers): ``(flat, inside)``, the row-major
    flat index ``row * W + col`` (clamped into the image) and whether the pixel lies in it.
    Computed once, it serves every image of that size (:func:`take_nearest`)."""
    H, W = hw
    col, row = _nearest_int(uu), _nearest_int(vv)
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    flat = jax.lax.clamp(0, row, H - 1) * W + jax.lax.clamp(0, col, W - 1)
    return flat, inside


def take_nearest(img, flat, inside):
    """``img`` ``[H, W, ...]`` at the pixels of :func:`nearest_pixels` (zero outside the
    image): ``flat.shape + img.shape[2:]``. One gather of the flattened image (the index is
    in range by construction), a fraction of the program that 2-D fancy indexing lowers to."""
    img = jnp.asarray(img)
    rest = img.shape[2:]
    rows = img.reshape((img.shape[0] * img.shape[1],) + rest)
    dims = jax.lax.GatherDimensionNumbers(
        offset_dims=tuple(range(flat.ndim, flat.ndim + len(rest))), collapsed_slice_dims=(0,),
        start_index_map=(0,))
    val = jax.lax.gather(rows, flat[..., None], dims, (1,) + rest,
                         mode=jax.lax.GatherScatterMode.PROMISE_IN_BOUNDS)
    keep = jax.lax.broadcast_in_dim(inside, val.shape, tuple(range(flat.ndim)))
    return jax.lax.select(keep, val, jnp.zeros_like(val))


def sample_nearest(img, uu, vv):
    """Nearest-pixel values of ``img`` ``[H, W, ...]`` at source coordinates ``uu``, ``vv``
    (any equal shapes; pixel centres at integers); zero outside the image. Nearest (not
    bilinear) so that values at silhouettes never mix object and background."""
    img = jnp.asarray(img)
    return take_nearest(img, *nearest_pixels(img.shape[:2], uu, vv))


def luma(rgb) -> jax.Array:
    """ITU-R BT.601 luma ``0.299 R + 0.587 G + 0.114 B`` of ``rgb`` ``[..., 3]`` (the weights
    of OpenCV's ``COLOR_RGB2GRAY``) as ``[...]`` floats (float32, or the input's float dtype),
    in the units of ``rgb`` (uint8 or 0..255 floats give 0..255; 0..1 floats give 0..1)."""
    x = jnp.asarray(rgb)
    if x.ndim < 1 or x.shape[-1] != 3:
        raise ValueError(f"rgb: got shape {tuple(x.shape)}, expected [..., 3] RGB")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.float32)
    return 0.299 * x[..., 0] + 0.587 * x[..., 1] + 0.114 * x[..., 2]


def crop_view(rgb, mask, K, depth=None, *, out_hw=(256, 256), margin: float = 0.1) -> Crop:
    """Crop one view around its mask (unbatched; ``vmap`` for batches).

    Args:
      rgb: ``[H, W, 3]`` uint8 or float; mask: ``[H, W]`` bool; K: ``[3, 3]``;
      depth: optional ``[H, W]`` metres (resampled nearest, so no depth mixing at edges).
    Returns:
      :class:`Crop`. RGB is bilinear, mask and depth nearest-neighbour.
    """
    mask = jnp.asarray(mask, bool)
    box, valid = mask_box(mask, margin)
    uu, vv = _grid(box, out_hw)
    rgb_c = _sample_bilinear(jnp.asarray(rgb, jnp.float32), uu, vv)
    mask_c = sample_nearest(mask, uu, vv)
    depth_c = None if depth is None else sample_nearest(jnp.asarray(depth, jnp.float32), uu, vv)
    K_c = crop_intrinsics(K, box, out_hw)
    return Crop(rgb_c, mask_c, depth_c, K_c, box, valid)


def uncrop_points(uv_crop: jax.Array, box: jax.Array, out_hw) -> jax.Array:
    """Crop pixel coordinates ``[..., N, 2]`` -> source image pixel coordinates."""
    h, w = out_hw
    sx = (box[..., 2] - box[..., 0]) / w
    sy = (box[..., 3] - box[..., 1]) / h
    u = box[..., 0, None] + (uv_crop[..., 0] + 0.5) * sx[..., None]
    v = box[..., 1, None] + (uv_crop[..., 1] + 0.5) * sy[..., None]
    return jnp.stack([u, v], -1)
