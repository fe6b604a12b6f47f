import numpy as np
import pytest

from singref6d_jax.data.synthetic import make_pair
from singref6d_jax.matching import matches_in_masks
from singref6d_jax.matching.sift import SiftConfig, sift_match, sift_match_batch
from testing.problems import match_reprojection_error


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
    err = match_reprojection_error(pair, k0, k1)
    assert np.median(err) < 2.0 and (err < 4).mean() > 0.8


def test_affine_simulation_matches_a_wide_viewpoint_gap():
    # a 75 degree gap: plain SIFT finds few right matches, ASIFT's simulated tilts many
    pair = make_pair("box", axis="x", angle_deg=75, hw=(240, 320), distance=0.3)
    right = {}
    for tilt in (0, 4):
        m = sift_match(pair.query.rgb, pair.ref.rgb, pair.query.mask, pair.ref.mask,
                       SiftConfig(num_slots=1024, affine_tilt=tilt))
        v = np.asarray(m.valid)
        k0, k1 = np.asarray(m.kpts0)[v], np.asarray(m.kpts1)[v]
        assert _mask_at(pair.query.mask, k0).all() and _mask_at(pair.ref.mask, k1).all()
        right[tilt] = int((match_reprojection_error(pair, k0, k1) < 3).sum())
        if tilt:
            # one match per query pixel and per reference pixel: duplicates merged
            for k in (k0, k1):
                assert len(np.unique(np.round(k).astype(int), axis=0)) == len(k)
            assert np.all(np.diff(np.asarray(m.score)[v]) <= 0)
    assert right[4] >= 15 and right[4] >= 3 * max(right[0], 1), right


def test_merge_duplicates_keeps_the_best_score_per_pixel():
    from singref6d_jax.matching.sift import _merge_duplicates

    k0 = np.array([[10.2, 5.0], [10.0, 5.1], [30.0, 7.0], [50.0, 9.0]], np.float32)
    k1 = np.array([[1.0, 1.0], [2.0, 2.0], [2.1, 1.9], [80.0, 8.0]], np.float32)
    sc = np.array([0.2, 0.5, 0.4, 0.1], np.float32)
    a, b, s = _merge_duplicates(k0, k1, sc)
    # slot 0 loses its query pixel to slot 1 (0.5 > 0.2); slot 2 its reference pixel to slot 1
    np.testing.assert_array_equal(s, sc[[1, 3]])
    np.testing.assert_array_equal(a, k0[[1, 3]])
    np.testing.assert_array_equal(b, k1[[1, 3]])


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
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="affine_tilt"):
            SiftConfig(affine_tilt=bad)
    with pytest.raises(ValueError, match="image0"):
        sift_match(pair.query.rgb.astype(np.float32), pair.ref.rgb)
    with pytest.raises(ValueError, match="mask1"):
        sift_match(pair.query.rgb, pair.ref.rgb, None, np.ones((3, 3), bool))
    with pytest.raises(ValueError, match="images1"):
        sift_match_batch([pair.query.rgb] * 2, [pair.ref.rgb])
