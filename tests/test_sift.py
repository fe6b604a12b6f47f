import numpy as np
import pytest

from singref6d_jax.data.synthetic import make_pair
from singref6d_jax.matching import matches_in_masks
from singref6d_jax.matching.sift import SiftConfig, sift_match, sift_match_batch


@pytest.fixture(scope="module")
def pair():
    return make_pair("box", axis="z", angle_deg=30, hw=(240, 320), distance=0.3)


def _mask_at(mask, uv):
    return mask[np.round(uv[:, 1]).astype(int), np.round(uv[:, 0]).astype(int)]


def test_sift_matches_inside_masks_and_geometrically_right(pair):
    m = sift_match(pair.query.rgb, pair.ref.rgb, pair.query.mask, pair.ref.mask, SiftConfig(num_slots=256))
    v = np.asarray(m.valid)
    assert m.kpts0.shape == (256, 2) and m.score.shape == (256,)
    assert v.sum() >= 15
    assert v[: v.sum()].all() and not v[v.sum():].any()           # valid slots first
    assert np.all(np.diff(np.asarray(m.score)[v]) <= 0)            # sorted by score
    k0, k1 = np.asarray(m.kpts0)[v], np.asarray(m.kpts1)[v]
    assert _mask_at(pair.query.mask, k0).all() and _mask_at(pair.ref.mask, k1).all()
    # ground truth: project the query point (exact depth) into the reference
    q = pair.query
    z = q.depth[np.round(k0[:, 1]).astype(int), np.round(k0[:, 0]).astype(int)]
    K = q.K.astype(np.float64)
    p = np.stack([(k0[:, 0] - K[0, 2]) / K[0, 0] * z, (k0[:, 1] - K[1, 2]) / K[1, 1] * z, z], -1)
    pr = p @ pair.T_q2r[:3, :3].T + pair.T_q2r[:3, 3]
    uv = pr[:, :2] / pr[:, 2:] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    err = np.linalg.norm(uv - k1, axis=-1)
    assert np.median(err) < 2.0 and (err < 4).mean() > 0.8


def test_sift_empty_mask_and_batch(pair):
    empty = np.zeros_like(pair.query.mask)
    m = sift_match(pair.query.rgb, pair.ref.rgb, empty, pair.ref.mask)
    assert not np.asarray(m.valid).any()
    b = sift_match_batch([pair.query.rgb] * 2, [pair.ref.rgb] * 2, [pair.query.mask, empty],
                         [pair.ref.mask] * 2, SiftConfig(num_slots=64))
    assert b.kpts0.shape == (2, 64, 2)
    assert np.asarray(b.valid[0]).any() and not np.asarray(b.valid[1]).any()


def test_matches_in_masks_filters(pair):
    m = sift_match(pair.query.rgb, pair.ref.rgb, None, None, SiftConfig(num_slots=512))
    assert not _mask_at(pair.query.mask, np.asarray(m.kpts0)[np.asarray(m.valid)]).all()
    f = matches_in_masks(m, pair.query.mask, pair.ref.mask)
    v = np.asarray(f.valid)
    assert v.sum() > 0
    assert _mask_at(pair.query.mask, np.asarray(f.kpts0)[v]).all()
    assert _mask_at(pair.ref.mask, np.asarray(f.kpts1)[v]).all()


def test_bad_input(pair):
    with pytest.raises(ValueError, match="image0"):
        sift_match(pair.query.rgb.astype(np.float32), pair.ref.rgb)
    with pytest.raises(ValueError, match="mask1"):
        sift_match(pair.query.rgb, pair.ref.rgb, None, np.ones((3, 3), bool))
    with pytest.raises(ValueError, match="images1"):
        sift_match_batch([pair.query.rgb] * 2, [pair.ref.rgb])
