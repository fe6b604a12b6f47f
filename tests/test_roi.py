import jax
import numpy as np

from singref6d_jax.data.synthetic import make_pair
from singref6d_jax.geometry import backproject_points
from singref6d_jax.roi import crop_view, mask_box, uncrop_points


def test_crop_preserves_geometry():
    """Crop pixels back-projected with the crop K land where the full-image pixels do."""
    p = make_pair("mug", hw=(120, 160), distance=0.3)
    q = p.query
    c = jax.jit(lambda r, m, K, d: crop_view(r, m, K, d, out_hw=(64, 64)))(q.rgb, q.mask, q.K, q.depth)
    assert c.rgb.shape == (64, 64, 3) and c.mask.shape == (64, 64) and bool(c.valid)
    v, u = np.nonzero(np.asarray(c.mask))
    uv_c = np.stack([u, v], -1).astype(np.float32)
    pts_c = np.asarray(backproject_points(uv_c, np.asarray(c.depth)[v, u], c.K))
    uv_src = np.asarray(uncrop_points(uv_c, c.box, (64, 64)))
    # nearest-neighbour resampling: the source pixel that was read
    r, cc = np.round(uv_src[:, 1]).astype(int), np.round(uv_src[:, 0]).astype(int)
    assert q.mask[r, cc].all()
    pts_src = np.asarray(backproject_points(uv_src, q.depth[r, cc], q.K))
    np.testing.assert_allclose(pts_c, pts_src, atol=1e-5)
    # the crop is square around the mask and contains all of it
    x0, y0, x1, y1 = np.asarray(c.box)
    assert abs((x1 - x0) - (y1 - y0)) < 1e-4
    vv, uu = np.nonzero(q.mask)
    assert uu.min() > x0 and uu.max() < x1 and vv.min() > y0 and vv.max() < y1
    # bilinear RGB at an integer-aligned source pixel equals that pixel
    assert np.abs(np.asarray(c.rgb)[v, u] - q.rgb[r, cc]).mean() < 40


def test_empty_mask_is_flagged():
    box, valid = mask_box(np.zeros((10, 12), bool))
    assert not bool(valid)
    np.testing.assert_allclose(np.asarray(box), [-0.5, -0.5, 11.5, 9.5])


def test_nearest_pixel_sampling_equals_numpy_indexing():
    """sample_nearest (and nearest_pixels + take_nearest, one index for several images):
    the value of the pixel whose centre is nearest (half to even), zero outside the image,
    for scalar and multi-channel images of several dtypes, eager and jitted."""
    from singref6d_jax.roi import nearest_pixels, sample_nearest, take_nearest

    rng = np.random.default_rng(0)
    u = rng.uniform(-3.0, 43.0, (3, 40)).astype(np.float32)
    v = rng.uniform(-3.0, 33.0, (3, 40)).astype(np.float32)
    u[0, :4] = [0.5, 1.5, -0.5, 39.5]                 # ties round half to even
    col, row = np.rint(u).astype(int), np.rint(v).astype(int)
    inside = (col >= 0) & (col < 40) & (row >= 0) & (row < 30)
    assert 0.05 < (~inside).mean() < 0.5
    for shape in [(30, 40), (30, 40, 3), (30, 40, 2, 2)]:
        for dt in (np.float32, np.uint8, bool):
            img = (rng.uniform(0, 255, shape) > 100) if dt is bool else \
                rng.uniform(0, 255, shape).astype(dt)
            want = img[np.clip(row, 0, 29), np.clip(col, 0, 39)]
            want[~inside] = 0
            for got in (sample_nearest(img, u, v), jax.jit(sample_nearest)(img, u, v),
                        take_nearest(img, *nearest_pixels(shape[:2], u, v))):
                assert got.dtype == img.dtype and got.shape == want.shape
                np.testing.assert_array_equal(np.asarray(got), want)
    # integer coordinates are pixel indices as they are
    idx = np.array([[0, 5, 39, 40]])
    got = sample_nearest(np.arange(1200.0).reshape(30, 40), idx, np.zeros_like(idx))
    np.testing.assert_array_equal(np.asarray(got), [[0.0, 5.0, 39.0, 0.0]])
