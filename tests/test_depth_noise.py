"""The depth-error model of the evaluation (singref6d_jax.data.depth_noise): seeded, per
view, each term what it says, the input never written, and its spec text parsed strictly."""
import numpy as np
import pytest

from singref6d_jax.data.depth_noise import (DEPTH_NOISE_CONDITIONS, DepthNoise, corrupt_pair,
                                            parse_depth_noise)

HW = (48, 64)


def _depths(seed=0):
    rng = np.random.default_rng(seed)
    q = rng.uniform(0.3, 0.6, HW).astype(np.float32)
    r = rng.uniform(0.3, 0.6, HW).astype(np.float32)
    q[:5, :7] = 0.0                                       # missing depth stays missing
    return q, r


def test_seeded_per_pair_and_input_untouched():
    q, r = _depths()
    q0, r0 = q.copy(), r.copy()
    m = DepthNoise(0.03, 0.03, 0.003)
    a = corrupt_pair(m, q, r, seed=4, pair=7)
    b = corrupt_pair(m, q, r, seed=4, pair=7)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)               # same seed and pair: same draws
    np.testing.assert_array_equal(q, q0)                  # the inputs are never written
    np.testing.assert_array_equal(r, r0)
    c = corrupt_pair(m, q, r, seed=4, pair=8)
    d = corrupt_pair(m, q, r, seed=5, pair=7)
    assert not np.array_equal(a[2], c[2]) and not np.array_equal(a[2], d[2])
    qc, rc, fq, fr = a
    assert qc.dtype == np.float32 and rc.dtype == np.float32
    np.testing.assert_array_equal(qc == 0, q == 0)
    np.testing.assert_allclose(qc[q > 0], (q * fq)[q > 0], rtol=1e-6)
    np.testing.assert_allclose(rc, r * fr, rtol=1e-6)


def test_each_term_as_documented():
    q, r = _depths(1)
    # scale only: one constant factor per view, 1 + c s and 1 - c s, c = +-1 per pair
    _, _, fq, fr = corrupt_pair(DepthNoise(scale=0.05), q, r, seed=0, pair=3)
    assert np.ptp(fq) == 0 and np.ptp(fr) == 0
    np.testing.assert_allclose(sorted([fq[0, 0], fr[0, 0]]), [0.95, 1.05], rtol=1e-6)
    assert np.isclose(fq[0, 0] + fr[0, 0], 2.0)
    signs = {float(np.sign(corrupt_pair(DepthNoise(scale=0.05), q, r, seed=0, pair=p)[2][0, 0]
                           - 1)) for p in range(16)}
    assert signs == {-1.0, 1.0}                          # both directions occur
    # smooth only: within 1 +- smooth, reaching the bound (normalised field), low frequency
    big = np.ones((480, 640), np.float32)
    _, _, fq, fr = corrupt_pair(DepthNoise(smooth=0.04), big, big, seed=0, pair=3)
    for f in (fq, fr):
        amp = np.abs(f - 1).max()
        assert amp <= 0.04 + 1e-6 and amp > 0.035
        # 1-2.5 cycles a frame: neighbouring pixels differ by a few percent of the amplitude
        assert max(np.abs(np.diff(f, axis=0)).max(), np.abs(np.diff(f, axis=1)).max()) \
            < 0.1 * amp
    assert not np.allclose(fq, fr)                       # drawn per view
    # noise only: zero-mean, per-pixel, std as given
    _, _, fq, _ = corrupt_pair(DepthNoise(noise=0.01), np.ones((200, 200), np.float32),
                               np.ones((200, 200), np.float32), seed=0, pair=0)
    assert abs(float(np.std(fq)) - 0.01) < 0.0005 and abs(float(np.mean(fq)) - 1) < 0.0005
    # exact: factors 1, the depth returned as it was
    qc, rc, fq, fr = corrupt_pair(DepthNoise(), q, r, seed=0, pair=0)
    assert np.all(fq == 1) and np.all(fr == 1)
    np.testing.assert_array_equal(qc, q)


def test_spec_text_and_conditions():
    assert parse_depth_noise("scale=0.03,smooth=0.03,noise=0.003") == DepthNoise(0.03, 0.03,
                                                                                 0.003)
    assert parse_depth_noise(" smooth = 0.02 ") == DepthNoise(smooth=0.02)
    assert parse_depth_noise(None).exact and parse_depth_noise("none").exact
    assert parse_depth_noise("typical") == DEPTH_NOISE_CONDITIONS["typical"]
    assert list(DEPTH_NOISE_CONDITIONS) == ["exact", "mild", "typical", "poor"]
    m = DepthNoise(0.08, 0.05, 0.003)
    assert parse_depth_noise(m.spec()) == m
    for bad, msg in [("scale=0.03,blur=1", "names scale, smooth, noise"),
                     ("scale=0.03,scale=0.04", "scale twice"),
                     ("scale=abc", "expected terms"),
                     ("scale=0.7", "scale: got 0.7"),
                     ("noise=1e-3.2", "not a number")]:
        with pytest.raises(ValueError, match=msg):
            parse_depth_noise(bad)
    with pytest.raises(ValueError, match="query_depth: got shape"):
        corrupt_pair(m, np.ones(5, np.float32), np.ones(HW, np.float32), seed=0, pair=0)
