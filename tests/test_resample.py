"""Resamplers vs PyTorch's F.interpolate and OpenCV's cv2.resize (non-square, batch 2)."""

from __future__ import annotations

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from singref6d_jax.models import resample as rs

torch = pytest.importorskip("torch")
F = torch.nn.functional
cv2 = pytest.importorskip("cv2")

jax.config.update("jax_default_matmul_precision", "highest")

# Most parity tests call the resamplers jitted: one program per case instead of ~10 eager
# ops, each compiled for its shape (the checks and the NumPy weights run at trace time, as
# eagerly). test_bicubic_size_matches_torch stays eager: its align_corners=True cases run
# the ops the False ones compiled (same shapes), where jitted they would be new programs.
bicubic_scale_factor = jax.jit(rs.resize_bicubic_torch, static_argnames="scale_factor")
bilinear_align_corners = jax.jit(rs.resize_bilinear_align_corners, static_argnums=1)
cubic_cv2 = jax.jit(rs.resize_cubic_cv2, static_argnums=1)


def _x(shape, seed=0):
    return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


def _torch_nhwc(x, **kw):
    t = torch.from_numpy(x).permute(0, 3, 1, 2)
    return F.interpolate(t, **kw).permute(0, 2, 3, 1).numpy()


def _rel(a, ref):
    return float(np.abs(np.asarray(a, np.float64) - ref).max() / np.abs(ref).max())


@pytest.mark.parametrize("grid", [(37, 50), (13, 18), (50, 37), (60, 71)])
def test_bicubic_scale_factor_matches_torch(grid):
    """The DINOv2 position-embedding interpolation: 37x37 -> (h, w) with scale factors
    ((h + 0.1) / 37, (w + 0.1) / 37) (PyTorch maps coordinates with 1/scale_factor)."""
    x = _x((2, 37, 37, 6))
    sf = ((grid[0] + 0.1) / 37, (grid[1] + 0.1) / 37)
    ref = _torch_nhwc(x, scale_factor=sf, mode="bicubic", antialias=False)
    ours = bicubic_scale_factor(x, scale_factor=sf)
    assert ours.shape == ref.shape == (2, *grid, 6)
    assert _rel(ours, ref) < 1e-6
    # the size-based map is a different function: the test can tell them apart
    by_size = _torch_nhwc(x, size=grid, mode="bicubic", align_corners=False)
    assert _rel(by_size, ref) > 1e-2


@pytest.mark.parametrize("size", [(37, 50), (13, 18), (90, 41)])
@pytest.mark.parametrize("align_corners", [False, True])
def test_bicubic_size_matches_torch(size, align_corners):
    x = _x((2, 37, 29, 3), seed=1)
    ref = _torch_nhwc(x, size=size, mode="bicubic", align_corners=align_corners)
    ours = rs.resize_bicubic_torch(jnp.asarray(x), size=size, align_corners=align_corners)
    assert _rel(ours, ref) < 1e-6


@pytest.mark.parametrize("size", [(74, 100), (5, 9), (1, 3), (296, 400), (19, 25)])
def test_bilinear_align_corners_matches_torch(size):
    x = _x((2, 19, 25, 4), seed=2)
    ref = _torch_nhwc(x, size=size, mode="bilinear", align_corners=True)
    ours = bilinear_align_corners(x, size)
    assert ours.shape == ref.shape
    assert _rel(ours, ref) < 1e-6
    # and it is not the half-pixel (align_corners=False) resize
    if size not in ((19, 25), (1, 3)):
        assert _rel(_torch_nhwc(x, size=size, mode="bilinear", align_corners=False), ref) > 1e-3


@pytest.mark.parametrize("src,size", [((480, 640), (518, 686)), ((300, 451), (518, 784)),
                                      ((300, 200), (100, 67))])
def test_cubic_cv2_matches_opencv(src, size):
    """cv2.INTER_CUBIC on a float64 image (the DAv2 preprocessing): ours in float32 agrees to
    float32 rounding; PyTorch's size-based bicubic (same kernel) differs by ~1e-5."""
    img = np.random.default_rng(3).random((*src, 3))
    ref = cv2.resize(img, (size[1], size[0]), interpolation=cv2.INTER_CUBIC)
    ours = np.asarray(cubic_cv2(img.astype(np.float32), size))
    assert ours.shape == ref.shape
    assert np.abs(ours - ref).max() < 2e-6
    # batched input gives the same per image
    both = np.asarray(cubic_cv2(np.stack([img, img[::-1]]).astype(np.float32), size))
    np.testing.assert_allclose(both[0], ours, atol=1e-6)
    np.testing.assert_allclose(both[1], cv2.resize(np.ascontiguousarray(img[::-1]), (size[1], size[0]),
                                                   interpolation=cv2.INTER_CUBIC), atol=2e-6)


def test_weights_partition_unity():
    for fn, args in [(rs.torch_bicubic_weights, (37, 50)), (rs.cv2_cubic_weights, (480, 518)),
                     (rs.torch_bilinear_align_corners_weights, (19, 74))]:
        idx, w = fn(*args)
        assert idx.shape == w.shape and idx.shape[0] == args[1]
        assert idx.min() >= 0 and idx.max() < args[0]
        np.testing.assert_allclose(w.sum(-1), 1.0, atol=1e-6)


def test_jit_and_unbatched():
    x = _x((37, 37, 2))
    f = jax.jit(lambda a: rs.resize_bicubic_torch(a, scale_factor=(50.1 / 37, 20.1 / 37)))
    out = f(jnp.asarray(x))
    assert out.shape == (50, 20, 2)
    ref = _torch_nhwc(x[None], scale_factor=(50.1 / 37, 20.1 / 37), mode="bicubic")[0]
    assert _rel(out, ref) < 1e-6


@pytest.mark.parametrize("call,match", [
    (lambda: rs.resize_bilinear_align_corners(jnp.zeros((4, 4)), (2, 2)), "shape"),
    (lambda: rs.resize_bilinear_align_corners(jnp.zeros((1, 4, 4, 1), jnp.int32), (2, 2)), "dtype"),
    (lambda: rs.resize_bilinear_align_corners(jnp.zeros((1, 0, 4, 1)), (2, 2)), "empty"),
    (lambda: rs.resize_bilinear_align_corners(jnp.zeros((1, 4, 4, 1)), (0, 2)), "size"),
    (lambda: rs.resize_cubic_cv2(jnp.zeros((1, 4, 4, 1)), (2,)), "size"),
    (lambda: rs.resize_bicubic_torch(jnp.zeros((1, 4, 4, 1))), "exactly one"),
    (lambda: rs.resize_bicubic_torch(jnp.zeros((1, 4, 4, 1)), size=(2, 2), scale_factor=(1, 1)), "exactly one"),
    (lambda: rs.resize_bicubic_torch(jnp.zeros((1, 4, 4, 1)), scale_factor=(0.1, 1.0)), "scale_factor"),
])
def test_bad_input(call, match):
    with pytest.raises(ValueError, match=match):
        call()
