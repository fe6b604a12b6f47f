import functools

import jax
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from singref6d_jax import pose
from testing.problems import angle_deg, rigid_problem

_problem = functools.partial(rigid_problem, outlier_frac=0.6)   # 60 % outliers unless given
# The library's functions run jitted, as RANSAC and ICP call them, and the tests' own
# arithmetic in NumPy: run eagerly, op by op, every primitive compiles again for each new
# shape. Each point count compiles its own program (RANSAC's take seconds each), so the
# problems share counts: P slots for Procrustes (fewer points padded with zero weights), and
# N points for RANSAC in the default configuration, with ``valid`` given (ALL: the default
# None is another signature, which the other configurations' problems keep).
_procrustes = jax.jit(pose.weighted_procrustes)
_spectral_filter = jax.jit(pose.spectral_filter, static_argnames=("sigma", "iters"))
_span_ratio = jax.jit(pose.span_ratio)
P = 64
N = 300
ALL = np.ones(N, bool)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 100_000), st.integers(3, 60))
def test_procrustes_exact_noiseless(seed, n):
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    t = rng.normal(size=3)
    src = rng.normal(size=(n, 3))
    dst = src @ R.T + t
    pad = np.zeros((P - n, 3))                           # n points in P slots
    T, ok = _procrustes(np.r_[src, pad].astype(np.float32), np.r_[dst, pad].astype(np.float32),
                        (np.arange(P) < n).astype(np.float32))
    T = np.asarray(T)
    assert bool(ok)
    np.testing.assert_allclose(T[:3, :3], R, atol=2e-4)
    np.testing.assert_allclose(T[:3, 3], t, atol=2e-4)
    assert abs(np.linalg.det(T[:3, :3]) - 1) < 1e-4


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 100_000))
def test_procrustes_permutation_and_zero_weight_padding(seed):
    rng = np.random.default_rng(seed)
    src = rng.normal(size=(20, 3)).astype(np.float32)
    dst = (src @ Rotation.random(random_state=seed).as_matrix().T + 0.3 + rng.normal(0, 0.05, (20, 3))).astype(np.float32)
    w = rng.uniform(0.1, 1, 20).astype(np.float32)
    T1, _ = _procrustes(src, dst, w)
    perm = rng.permutation(20)
    T2, _ = _procrustes(src[perm], dst[perm], w[perm])
    pad = rng.normal(size=(P - 20, 3)).astype(np.float32) * 100
    T3, _ = _procrustes(np.concatenate([src, pad]), np.concatenate([dst, -pad]),
                        np.concatenate([w, np.zeros(P - 20, np.float32)]))
    np.testing.assert_allclose(T1, T2, atol=1e-5)
    np.testing.assert_allclose(T1, T3, atol=1e-5)


def test_procrustes_reflection_safe_and_zero_weight():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3)).astype(np.float32)    # the count of the test above
    dst = src * np.array([1, 1, -1], np.float32)          # a mirror: best proper rotation
    T, ok = _procrustes(src, dst)
    assert bool(ok) and np.linalg.det(np.asarray(T)[:3, :3]) > 0.999
    T, ok = _procrustes(src, dst, np.zeros(20, np.float32))
    assert not bool(ok)
    np.testing.assert_array_equal(np.asarray(T), np.eye(4))
    # batched
    Tb, okb = _procrustes(np.stack([src, src]), np.stack([src + 1, dst]))
    assert Tb.shape == (2, 4, 4) and okb.shape == (2,)
    np.testing.assert_allclose(np.asarray(Tb)[0, :3, 3], [1, 1, 1], atol=1e-5)


@pytest.mark.parametrize("prefilter", [None, "spectral"])
def test_ransac_60pct_outliers(prefilter):
    src, dst, R, t, inl = _problem(1, n=N, outlier_frac=0.6)
    cfg = pose.RansacConfig(prefilter=prefilter)
    res = pose.solve_pose(jax.random.PRNGKey(0), src, dst, ALL, cfg=cfg)
    assert bool(res.valid)
    assert angle_deg(res.T, R) < 1.0
    assert np.linalg.norm(np.asarray(res.T)[:3, 3] - t) < 0.002
    found = np.asarray(res.inliers)
    assert (found & inl).sum() > 0.9 * inl.sum()      # recovers the true inliers
    assert int(res.num_inliers) == found.sum()


def test_ransac_padding_and_determinism():
    n = 2 * N // 3                                       # + N / 3 padding slots: N in all
    src, dst, R, t, _ = _problem(2, n=n, outlier_frac=0.5)
    pad = np.full((N - n, 3), 7.0, np.float32)
    valid = np.r_[np.ones(n, bool), np.zeros(N - n, bool)]
    k = jax.random.PRNGKey(3)
    a = pose.solve_pose(k, np.r_[src, pad], np.r_[dst, -pad], valid)
    b = pose.solve_pose(k, np.r_[src, pad], np.r_[dst, -pad], valid)
    np.testing.assert_array_equal(np.asarray(a.T), np.asarray(b.T))
    assert not np.asarray(a.inliers)[n:].any()
    assert angle_deg(a.T, R) < 1.5
    # NaN entries that are marked valid are ignored rather than poisoning the result
    src2 = np.r_[src, pad].copy()
    src2[n:] = np.nan
    c = pose.solve_pose(k, src2, np.r_[dst, -pad], np.ones(N, bool))
    assert bool(c.valid) and np.all(np.isfinite(np.asarray(c.T)))


def test_ransac_invalid_cases_never_nan():
    k = jax.random.PRNGKey(0)
    src = np.random.default_rng(0).normal(size=(N, 3)).astype(np.float32)
    line = np.outer(np.arange(N), [1, 2, 3]).astype(np.float32) * 0.01
    cases = {
        "two valid": (src, src + 1, np.r_[np.ones(2, bool), np.zeros(N - 2, bool)]),
        "none valid": (src, src + 1, np.zeros(N, bool)),
        "collinear": (line, line + 1, np.ones(N, bool)),
        "coincident": (np.zeros((N, 3), np.float32), np.ones((N, 3), np.float32), np.ones(N, bool)),
    }
    for name, (s, d, v) in cases.items():
        r = pose.solve_pose(k, s, d, v)
        assert not bool(r.valid), name
        assert np.all(np.isfinite(np.asarray(r.T))), name
        np.testing.assert_array_equal(np.asarray(r.T), np.eye(4))
        assert int(r.num_inliers) == 0 and not np.asarray(r.inliers).any(), name


def test_ransac_batched_matches_single():
    p = [_problem(s, n=400, outlier_frac=0.4) for s in (5, 6)]
    src = np.stack([q[0] for q in p])
    dst = np.stack([q[1] for q in p])
    res = pose.solve_pose(jax.random.PRNGKey(1), src, dst)
    assert res.T.shape == (2, 4, 4) and res.valid.shape == (2,)
    for b in range(2):
        assert angle_deg(np.asarray(res.T)[b], p[b][2]) < 1.0


def test_spectral_filter_ranks_inliers():
    src, dst, _, _, inl = _problem(7, n=400, outlier_frac=0.5)
    s = np.asarray(_spectral_filter(src, dst, np.ones(400, bool), sigma=0.01))
    assert s[inl].mean() > 5 * s[~inl].mean()


def test_one_trace_per_shape():
    traces = []

    def f(key, s, d, v):
        traces.append(s.shape)
        return pose.ransac(key, s, d, v, cfg=pose.RansacConfig(num_hypotheses=64))

    # traced as a call traces (the same cache), not compiled: the traces are what is counted
    jf = jax.jit(f).trace
    for seed in range(3):
        src, dst, *_ = _problem(seed, n=100)
        jf(jax.random.PRNGKey(seed), src, dst, np.ones(100, bool))
    src, dst, *_ = _problem(0, n=120)
    jf(jax.random.PRNGKey(0), src, dst, np.ones(120, bool))
    assert traces == [(100, 3), (120, 3)]


def test_bad_input():
    k = jax.random.PRNGKey(0)
    x = np.zeros((10, 3), np.float32)
    with pytest.raises(ValueError, match="src"):
        pose.solve_pose(k, np.zeros((10, 2), np.float32), x)
    with pytest.raises(ValueError, match="dst"):
        pose.solve_pose(k, x, np.zeros((11, 3), np.float32))
    with pytest.raises(ValueError, match="valid"):
        pose.solve_pose(k, x, x, np.ones(9, bool))
    with pytest.raises(ValueError, match="dtype"):
        pose.solve_pose(k, np.zeros((10, 3), np.int32), x)
    with pytest.raises(ValueError, match="inlier_threshold"):
        pose.RansacConfig(inlier_threshold=0)
    with pytest.raises(ValueError, match="prefilter"):
        pose.RansacConfig(prefilter="pointdsc")


# ----------------------------------------------------------------------------- acceptance

from singref6d_jax import status as status_codes  # noqa: E402


def test_mirrored_cloud_has_no_rigid_answer_and_is_rejected():
    """dst = src mirrored: no rigid motion explains it; only a slab of points near the
    mirror plane fits any pose, too small a fraction to be a consensus."""
    rng = np.random.default_rng(3)
    src = (rng.uniform(-0.1, 0.1, (N, 3)) + [0, 0, 0.6]).astype(np.float32)
    dst = src * np.array([-1, 1, 1], np.float32)
    res = pose.solve_pose(jax.random.PRNGKey(0), src, dst, ALL)
    assert not bool(res.valid)
    assert int(res.status) == status_codes.NO_CONSENSUS
    np.testing.assert_array_equal(np.asarray(res.T), np.eye(4, dtype=np.float32))
    assert float(res.confidence) == 0.0
    # the old acceptance (count >= 3 and a plane span only) called this valid
    old = pose.RansacConfig(min_inliers=3, min_inlier_fraction=0.0, min_span=0.0)
    assert bool(pose.solve_pose(jax.random.PRNGKey(0), src, dst, cfg=old).valid)


def test_status_codes_of_each_failure():
    src, dst, R, t, inl = _problem(0, n=N, outlier_frac=0.3)
    key = jax.random.PRNGKey(1)
    ok = pose.solve_pose(key, src, dst, ALL)
    assert bool(ok.valid) and int(ok.status) == status_codes.OK
    assert 0.6 < float(ok.confidence) <= 1.0          # the inlier fraction (70 % inliers)
    two = np.zeros(N, bool)
    two[:2] = True
    r = pose.solve_pose(key, src, dst, valid=two)
    assert int(r.status) == status_codes.TOO_FEW_MATCHES and not bool(r.valid)
    rng = np.random.default_rng(0)
    noise = rng.uniform(-0.1, 0.1, (N, 3)).astype(np.float32)
    r = pose.solve_pose(key, src, noise, ALL)
    assert int(r.status) == status_codes.NO_CONSENSUS and not bool(r.valid)
    # all inliers on a line (plus outliers): rotation about the line is unobservable
    line = np.zeros((N, 3), np.float32)
    line[:, 0] = np.linspace(-0.1, 0.1, N)
    line[:, 2] = 0.6
    dst_l = line @ R.T.astype(np.float32) + t.astype(np.float32)
    mixed = np.where((np.arange(N) < 2 * N // 3)[:, None], dst_l, noise)
    r = pose.solve_pose(key, line + rng.normal(0, 1e-3, line.shape).astype(np.float32),
                        mixed.astype(np.float32), ALL)
    assert int(r.status) in (status_codes.DEGENERATE_INLIERS, status_codes.NO_CONSENSUS)
    assert not bool(r.valid)
    # a few inliers among many: enough in count but not in fraction
    src2, dst2, *_ = _problem(4, n=400, outlier_frac=0.95)
    r = pose.solve_pose(key, src2, dst2, cfg=pose.RansacConfig(num_hypotheses=4096,
                                                                min_inlier_fraction=0.2))
    assert int(r.status) == status_codes.NO_CONSENSUS and not bool(r.valid)


def test_span_ratio_line_patch_and_object():
    rng = np.random.default_rng(0)
    obj = rng.uniform(-0.1, 0.1, (400, 3)).astype(np.float32)
    allv = np.ones(400, bool)
    assert float(_span_ratio(obj, allv, allv)) > 0.5
    near = np.linalg.norm(obj, axis=1) < 0.02                   # a small patch
    assert float(_span_ratio(obj, near, allv)) < 0.15
    line = np.abs(obj[:, 1]) + np.abs(obj[:, 2]) < 0.01          # a thin rod along x
    assert float(_span_ratio(obj, line, allv)) < 0.05


_refine = jax.jit(pose.refine_similarity, static_argnames=("max_scale", "pixel_sigma",
                                                           "point_sigma", "iters",
                                                           "epipolar_sigma"))


def _similarity_problem(seed, n=48, slots=64, s_true=0.95, tilt_deg=0.0):
    """Two pinhole views of an object 0.45 m away: the query's points ``src`` (its depth
    off by ``1 / s_true``: ``s_true * src`` are the true points) and the reference's
    ``dst`` (optionally tilted by ``tilt_deg`` about its centroid, as a smooth depth
    distortion tilts a face), their exact pixels, padded from ``n`` to ``slots`` with
    garbage in the padding (weight 0)."""
    rng = np.random.default_rng(seed)
    K = np.array([[600.0, 0, 128], [0, 600.0, 128], [0, 0, 1]])
    X = rng.uniform(-0.06, 0.06, (n, 3)) + [0, 0, 0.45]          # query camera frame
    R = Rotation.from_euler("y", 35, degrees=True).as_matrix()
    c = np.array([0, 0, 0.45])
    t = c - R @ c + np.array([0.01, -0.02, 0.0])                # orbit the object
    Y = X @ R.T + t                                             # reference camera frame
    uv_q = X[:, :2] / X[:, 2:] * 600 + 128
    uv_r = Y[:, :2] / Y[:, 2:] * 600 + 128
    src = X / s_true
    dst = Y.copy()
    if tilt_deg:
        Rt = Rotation.from_euler("x", tilt_deg, degrees=True).as_matrix()
        m = dst.mean(0)
        dst = (dst - m) @ Rt.T + m
    pad = lambda a: np.r_[a, rng.normal(size=(slots - n, a.shape[1]))].astype(np.float32)
    w = (np.arange(slots) < n).astype(np.float32)
    T0 = np.eye(4)
    T0[:3, :3] = Rotation.from_euler("y", 31, degrees=True).as_matrix()    # 4 degrees off
    T0[:3, 3] = t + 0.01
    T_true = np.eye(4)
    T_true[:3, :3], T_true[:3, 3] = R, t
    return (T0.astype(np.float32), pad(src), pad(dst), w, pad(uv_q), pad(uv_r),
            K.astype(np.float32), T_true)


def test_refine_similarity_recovers_scale_and_rotation():
    """A relative scale of 0.95 and a start 4 degrees off: the similarity comes back within
    0.1 degree and 0.1 % of the scale; padded slots (weight 0, garbage points) change
    nothing; a face tilted by a distorted depth moves the rotation far less with the pixels
    than without them; fewer than 6 correspondences leave the pose as it was."""
    T0, src, dst, w, uq, ur, K, T_true = _similarity_problem(0)
    T, s, ok = (np.asarray(a) for a in _refine(T0, src, dst, w, uq, ur, K, K,
                                                 depth_error=0.03))
    assert bool(ok) and np.all(np.isfinite(T))
    assert angle_deg(T, T_true) < 0.1 and abs(float(s) - 0.95) < 0.001
    np.testing.assert_allclose(T[:3, 3], T_true[:3, 3], atol=5e-4)
    # the padding's garbage is never read
    T0b, srcb, dstb, wb, uqb, urb, _, _ = _similarity_problem(0)
    srcb[48:] *= 7.0
    urb[48:] += 50.0
    Tb, sb, _ = _refine(T0b, srcb, dstb, wb, uqb, urb, K, K, depth_error=0.03)
    np.testing.assert_array_equal(np.asarray(Tb), T)
    # a 5-degree tilt of the reference face: the pixels hold the rotation
    T0, src, dst, w, uq, ur, K, T_true = _similarity_problem(1, tilt_deg=5.0)
    T, s, ok = _refine(T0, src, dst, w, uq, ur, K, K, depth_error=0.03)
    Tp, _, _ = _refine(T0, src, dst, w, uq, ur, K, K, depth_error=0.03, pixel_sigma=1e3,
                       epipolar_sigma=1e3)                      # pixels all but ignored
    # (the reference points reprojected into the query carry the tilt; the query points
    # reprojected into the reference and the epipolar residuals do not: it about halves)
    assert bool(ok) and angle_deg(T, T_true) < 0.6 * angle_deg(Tp, T_true)
    # too few correspondences: unchanged, scale 1, not ok
    w5 = (np.arange(64) < 5).astype(np.float32)
    T, s, ok = _refine(T0, src, dst, w5, uq, ur, K, K, depth_error=0.03)
    assert not bool(ok) and float(s) == 1.0
    np.testing.assert_array_equal(np.asarray(T), T0)
    # the scale stays within its bound
    T0, src, dst, w, uq, ur, K, T_true = _similarity_problem(2, s_true=0.7)
    _, s, ok = _refine(T0, src, dst, w, uq, ur, K, K, depth_error=0.03, max_scale=0.15)
    assert bool(ok) and 1 / 1.15 - 1e-5 <= float(s) <= 1.15 + 1e-5


def test_depth_aware_threshold():
    assert float(pose.depth_aware_threshold(0.01, 0.0, 0.5, 0.45)) == np.float32(0.01)
    np.testing.assert_allclose(float(pose.depth_aware_threshold(0.01, 0.03, 0.5, 0.4)),
                               np.hypot(0.01, 0.006), rtol=1e-6)
    for bad in (dict(max_scale=1.0), dict(max_scale=-0.1), dict(pixel_sigma=0.0),
                dict(epipolar_sigma=0.0), dict(depth_error_gain=-1.0)):
        with pytest.raises(ValueError, match=next(iter(bad))):
            pose.RansacConfig(**bad)
