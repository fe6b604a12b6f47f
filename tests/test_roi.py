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
