"""Dense verification of pose hypotheses (singref6d_jax.verify) and the verified RANSAC."""
import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from singref6d_jax import pose, status
from singref6d_jax.data.synthetic import make_pair
from singref6d_jax.roi import luma
from singref6d_jax.verify import (VerifyConfig, View, _nearest, consistency, make_verifier,
                                  object_points, perturbation_rotations, rotation_grid,
                                  split_thresholds)
from testing.problems import angle_deg

HW = (120, 160)

# The library's functions run compiled, and the tests' own arithmetic in NumPy: run eagerly,
# every jax.numpy op compiles a small program of its own for each new shape.
_object_points = jax.jit(object_points, static_argnums=2)
_consistency = jax.jit(consistency)
# the pipeline's grey image (BT.601 luma in [0, 1])
_gray = jax.jit(lambda rgb: luma(rgb) / 255.0)


@pytest.fixture(scope="module")
def pair():
    return make_pair("mug", axis="x", angle_deg=40, hw=HW, distance=0.3, seed=2)


def _views(p):
    return tuple(View(v.depth, v.mask, v.K, np.asarray(_gray(v.rgb))) for v in (p.query, p.ref))


@pytest.fixture(scope="module")
def points(pair):
    """128 object points of the pair's query view (``object_points`` with key 0), drawn
    without the gray image, which it does not read: the program of the small-mask test."""
    vq = _views(pair)[0]._replace(gray=None)
    pts, ok, _ = map(np.asarray, _object_points(jax.random.PRNGKey(0), vq, 128))
    return pts, ok



def _built(vq, vr, cfg):
    """The verifier ``make_verifier`` builds for ``cfg``, for its static fields only: built
    while tracing (``eval_shape``), so nothing runs or compiles."""
    out = []
    jax.eval_shape(lambda vq, vr: out.append(make_verifier(jax.random.PRNGKey(0), vq, vr, cfg)),
                   vq, vr)
    return out[0]


# Each check builds its verifier inside one compiled program (as the pipeline does): run
# eagerly, op by op, the same work takes over twice as long. The acceptance thresholds are
# passed as values (as the pipeline passes them): configurations that differ only in them
# share a program.
@partial(jax.jit, static_argnames=("cfg",))
def _scores_jit(key, vq, vr, Ts, th, cfg):
    return make_verifier(key, vq, vr, cfg, th).score(Ts, jnp.zeros(Ts.shape[0]))


def _scores(key, vq, vr, Ts, cfg):
    """``make_verifier(key, vq, vr, cfg).score(Ts, 0)``: (rank, confidence, accepted, strong)."""
    program, th = split_thresholds(cfg)
    return _scores_jit(key, vq, vr, Ts, th, program)


@partial(jax.jit, static_argnames=("cfg",))
def _hypotheses(key, vq, vr, cfg):
    """The geometric hypotheses of ``make_verifier(key, vq, vr, cfg)``."""
    return make_verifier(key, vq, vr, cfg).hypotheses


# The verified RANSAC also returns the verifier's geometric hypotheses and their confidence
# (None without): a test that checks both gets them from one program, not from two.
@partial(jax.jit, static_argnames=("rcfg", "vcfg"))
def _verified_ransac_jit(key_v, key, src, dst, valid, vq, vr, th, rcfg, vcfg):
    ver = make_verifier(key_v, vq, vr, vcfg, th)
    res = pose.ransac(key, src, dst, valid, cfg=rcfg, verify=ver)
    if not vcfg.geometric:
        return res, None, None
    hyp = ver.hypotheses
    return res, hyp, ver.score(hyp, jnp.zeros(hyp.shape[0]))[1]


def _verified_ransac(key_v, key, src, dst, valid, vq, vr, rcfg, vcfg):
    """``(PoseResult, hypotheses, their confidence)``."""
    program, th = split_thresholds(vcfg)
    return _verified_ransac_jit(key_v, key, src, dst, valid, vq, vr, th, rcfg, program)


def _padded(src, dst, n=64):
    """Correspondences padded to ``n`` slots (fixed-size match sets): src, dst, valid."""
    k = len(src)
    pad = np.zeros((n - k, 3), np.float32)
    return (np.concatenate([src, pad]), np.concatenate([dst, pad]),
            np.arange(n) < k)


def _wrong_hypotheses(p):
    """True T_q2r, the object turned 180° about its own (query-camera) vertical axis, and the
    true rotation with the translation mirrored (negated)."""
    T = np.asarray(p.T_q2r, np.float64)
    c = p.query.T_m2c[:3, 3].astype(np.float64)              # object centre, query camera
    flip = np.eye(4)
    flip[:3, :3] = Rotation.from_euler("y", 180, degrees=True).as_matrix()
    flip[:3, 3] = c - flip[:3, :3] @ c                        # rotate about the centre
    T_flip = T @ flip
    T_mir = T.copy()
    T_mir[:3, 3] = -T_mir[:3, 3]
    assert np.linalg.norm(T[:3, 3]) > 0.05            # the mirror moves the object visibly
    return np.stack([T, T_flip, T_mir]).astype(np.float32)


def test_verification_ranks_the_true_pose_first(pair):
    vq, vr = _views(pair)
    Ts = _wrong_hypotheses(pair)
    rank, conf, accept, _ = _scores(jax.random.PRNGKey(0), vq, vr, Ts, VerifyConfig())
    rank, conf, accept = map(np.asarray, (rank, conf, accept))
    assert np.argmax(rank) == 0 and conf[0] > conf[1:].max() + 0.2
    assert accept[0] and not accept[1:].any()
    assert np.all(np.isfinite(conf)) and np.all((0 <= conf) & (conf <= 1))


def test_consistency_counts_free_space_and_silhouette_violations(pair, points):
    vq, vr = _views(pair)
    pts, ok = points
    assert int(ok.sum()) == 128
    T = pair.T_q2r[None]
    good, bad, _ = map(np.asarray, _consistency(T, pts, ok, vr, 0.005))
    # moved 5 cm towards the reference camera: in front of the visible surface everywhere
    Tn = np.array(pair.T_q2r, np.float32)
    Tn[2, 3] -= 0.05
    g2, b2, _ = map(np.asarray, _consistency(Tn[None], pts, ok, vr, 0.005))
    # moved sideways by 30 cm: outside the reference mask
    Ts = np.array(pair.T_q2r, np.float32)
    Ts[0, 3] += 0.3
    g3, b3, _ = map(np.asarray, _consistency(Ts[None], pts, ok, vr, 0.005))
    assert float(good[0]) > 0.3 and float(bad[0]) < 0.05
    assert float(g2[0]) < 0.05 and float(b2[0]) > 0.5
    assert float(g3[0]) == 0.0 and float(b3[0]) == 1.0
    # the view's images are read at the same pixels: their sizes must agree
    with pytest.raises(ValueError, match=r"view_b.depth: got shape \(60, 80\), expected the "
                                         r"mask's \(120, 160\)"):
        _consistency(T, pts, ok, vr._replace(depth=vr.depth[::2, ::2]), 0.005)
    with pytest.raises(ValueError, match=r"gray_b: got shape \(120, 80\)"):
        _consistency(T, pts, ok, vr, 0.005, np.zeros(128, np.float32), vr.gray[:, ::2])


def test_object_points_pad_small_masks():
    # the image size and point count of the pair's sample (one program)
    depth = np.ones(HW, np.float32)
    mask = np.zeros(HW, bool)
    mask[3:5, 3:5] = True
    view = View(depth, mask, np.eye(3, dtype=np.float32))
    pts, ok, uv = map(np.asarray, _object_points(jax.random.PRNGKey(0), view, 128))
    np.testing.assert_array_equal(np.sort(uv[ok], 0)[[0, -1]], [[3, 3], [4, 4]])
    assert int(ok.sum()) == 4 and np.all(np.isfinite(pts))


def test_rotation_grid_is_orthonormal_and_covers_so3():
    R = rotation_grid(512).astype(np.float64)
    np.testing.assert_allclose(np.einsum("nji,njk->nik", R, R), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-5)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)
    # every random rotation has a grid rotation within ~25° (512 points on SO(3))
    Q = Rotation.random(200, random_state=0).as_matrix()
    d = angle_deg(Q[:, None].astype(np.float32), R[None])
    assert d.min(1).max() < 30.0


def _correspondences(p, points, n_true, n_wrong):
    """Query/ref 3-D correspondences: ``n_true`` consistent with the true pose and a larger
    consistent set with the 180°-flipped pose (a wrong consensus, as repeated texture gives).
    The query points are the first of ``points`` (the pair's: ``object_points`` ranks the
    mask's pixels by one random draw per key, so its first ``n`` points are those it samples
    for ``num=n``)."""
    rng = np.random.default_rng(0)
    pts, ok = points
    pts = pts[:n_true + n_wrong][ok[:n_true + n_wrong]]
    T_true, T_flip, _ = _wrong_hypotheses(p)
    move = lambda T, x: x @ T[:3, :3].T + T[:3, 3]                       # noqa: E731
    dst = np.concatenate([move(T_true, pts[:n_true]), move(T_flip, pts[n_true:])])
    dst = dst + rng.normal(0, 5e-4, dst.shape)
    return pts.astype(np.float32), dst.astype(np.float32)


def test_verified_ransac_beats_a_wrong_consensus(pair, points):
    src, dst, valid = _padded(*_correspondences(pair, points, 12, 40))
    cfg = pose.RansacConfig(min_inliers=3, min_inlier_fraction=0.0, top_k=16)
    key = jax.random.PRNGKey(0)
    plain = pose.solve_pose(key, src, dst, valid, cfg=cfg)
    vq, vr = _views(pair)
    checked, *_ = _verified_ransac(jax.random.PRNGKey(1), key, src, dst, valid, vq, vr, cfg,
                                   VerifyConfig())
    gt = pair.T_q2r
    assert angle_deg(plain.T, gt) > 90                                  # matches alone: wrong
    assert bool(checked.valid) and int(checked.status) == status.OK
    assert angle_deg(checked.T, gt) < 2.0
    assert 0.2 < float(checked.confidence) <= 1.0


def test_verification_rejects_when_no_hypothesis_fits(pair, points):
    """Only the flipped consensus and no geometric hypotheses: the verifier must reject it,
    with its own status. With the geometric hypotheses (the default) the two views alone
    give the true pose, accepted without match support (``strong_score``), never the
    flipped consensus."""
    src, dst, valid = _padded(*_correspondences(pair, points, 0, 60))
    cfg = pose.RansacConfig(min_inliers=3, min_inlier_fraction=0.0, top_k=16)
    vq, vr = _views(pair)
    res, *_ = _verified_ransac(jax.random.PRNGKey(1), jax.random.PRNGKey(0), src, dst, valid,
                               vq, vr, cfg, VerifyConfig(geometric=0))
    assert not bool(res.valid) and int(res.status) == status.REJECTED_BY_VERIFICATION
    np.testing.assert_array_equal(np.asarray(res.T), np.eye(4, dtype=np.float32))
    assert float(res.confidence) == 0.0
    res, *_ = _verified_ransac(jax.random.PRNGKey(1), jax.random.PRNGKey(0), src, dst, valid,
                               vq, vr, cfg, VerifyConfig())
    assert bool(res.valid) and int(res.status) == status.OK
    assert angle_deg(res.T, pair.T_q2r) < 10.0
    assert float(res.confidence) >= VerifyConfig().strong_score
    assert int(res.num_inliers) < cfg.min_inliers        # no support from the flipped matches


def test_geometric_hypotheses_and_icp_recover_a_pose_without_matches(pair):
    """No correspondences at all: the rotation grid + ICP, ranked densely, still find the
    pose; without match support it is accepted only above ``strong_score``. (The local
    search is off here, so that the candidates are the hypotheses alone.)"""
    vq, vr = _views(pair)
    cfg = VerifyConfig(geometric=1024, geometric_keep=32, geometric_icp_iters=10,
                       perturb_top=0)
    src = np.zeros((16, 3), np.float32)
    none = np.zeros(16, bool)
    res, hyp, conf = _verified_ransac(jax.random.PRNGKey(1), jax.random.PRNGKey(0), src, src,
                                      none, vq, vr, pose.RansacConfig(), cfg)
    assert hyp.shape == (32, 4, 4)
    gt = pair.T_q2r
    err = angle_deg(hyp, gt)
    conf = np.asarray(conf)
    assert err[np.argmax(conf)] < 10.0                  # the best-scored one is the pose
    assert conf[err > 30].max() < 0.5 * conf.max()
    assert np.all(np.isfinite(np.asarray(res.T)))
    if conf.max() >= cfg.strong_score:
        assert bool(res.valid) and angle_deg(res.T, gt) < 10.0
    else:                                               # too weak to stand without matches
        assert not bool(res.valid) and int(res.status) == status.TOO_FEW_MATCHES
    strong = VerifyConfig(geometric=1024, geometric_keep=32, min_score=0.5 * conf.max(),
                          strong_score=0.9 * conf.max(), perturb_top=0)
    res, *_ = _verified_ransac(jax.random.PRNGKey(1), jax.random.PRNGKey(0), src, src, none,
                               vq, vr, pose.RansacConfig(), strong)
    assert bool(res.valid) and int(res.status) == status.OK
    assert angle_deg(res.T, gt) < 10.0


def test_verified_ransac_one_trace_and_never_nan(pair, points):
    """The default dense check (geometric hypotheses and local search on) inside RANSAC: NaN
    points and a NaN query depth map give a finite, invalid result from the same compiled
    program (the one of test_verified_ransac_beats_a_wrong_consensus, when run first)."""
    vq, vr = _views(pair)
    cfg = pose.RansacConfig(min_inliers=3, min_inlier_fraction=0.0, top_k=16)
    src, dst, valid = _padded(*_correspondences(pair, points, 20, 10))
    a, *_ = _verified_ransac(jax.random.PRNGKey(0), jax.random.PRNGKey(0), src, dst, valid, vq,
                             vr, cfg, VerifyConfig())
    n = _verified_ransac_jit._cache_size()
    nan_q = View(np.full_like(vq.depth, np.nan), vq.mask, vq.K, vq.gray)
    b, *_ = _verified_ransac(jax.random.PRNGKey(1), jax.random.PRNGKey(1), src * np.nan, dst,
                             valid, nan_q, vr, cfg, VerifyConfig())
    assert _verified_ransac_jit._cache_size() == n
    for r in (a, b):
        assert np.all(np.isfinite(np.asarray(r.T))) and np.isfinite(float(r.confidence))
    assert bool(a.valid) and not bool(b.valid)


def test_perturbation_rotations_are_the_stated_turns():
    R = perturbation_rotations((5.0, 20.0))
    assert R.shape == (12, 3, 3) and R.dtype == np.float32
    np.testing.assert_allclose(np.einsum("pji,pjk->pik", R, R), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-6)
    rv = Rotation.from_matrix(R.astype(np.float64)).as_rotvec(degrees=True)    # [12, 3]
    np.testing.assert_allclose(np.linalg.norm(rv, axis=1), [5.0] * 6 + [20.0] * 6, atol=1e-4)
    # each turn is about one coordinate axis, and every axis comes with both signs
    axis = np.argmax(np.abs(rv), 1)
    assert np.all(np.abs(rv).max(1) == pytest.approx(np.linalg.norm(rv, axis=1)))
    for a in (5.0, 20.0):
        for ax in range(3):
            signs = np.sign(rv[(axis == ax) & np.isclose(np.linalg.norm(rv, axis=1), a), ax])
            assert sorted(signs) == [-1.0, 1.0]


@pytest.mark.parametrize("kw", [dict(perturb_top=-1), dict(perturb_icp_iters=-1),
                                dict(perturb_angles=(0.0,)), dict(perturb_angles=(5.0, 200.0)),
                                dict(perturb_angles=[5.0]), dict(perturb_angles=())])
def test_verify_config_rejects_bad_local_search(kw):
    with pytest.raises(ValueError, match="perturb"):
        VerifyConfig(**kw)
    VerifyConfig(perturb_top=0, perturb_angles=())          # off: no angles needed


# The local search's stages, in one program for their three tests (each reads its part; the
# thresholds are values): the candidate T [1, 4, 4] perturbed (each copy re-aligned by ICP)
# and climbed (the pattern search), the confidences of T and of both results, and the
# climbed poses' check of the pair's three poses of _wrong_hypotheses.
@partial(jax.jit, static_argnames=("cfg",))
def _local_search_jit(vq, vr, T, Ts, th, cfg):
    ver = make_verifier(jax.random.PRNGKey(0), vq, vr, cfg, th)
    Tp, Tc = ver.perturb(T), ver.climb(T)
    conf = lambda T: ver.score(T, jnp.zeros(T.shape[0]))[1]              # noqa: E731
    return dict(perturbed=Tp, climbed=Tc, conf=conf(T), conf_perturbed=conf(Tp),
                conf_climbed=conf(Tc), check=ver.climb_check(Ts))


def _local_search(pair, T, cfg=VerifyConfig(geometric=0)):
    program, th = split_thresholds(cfg)
    out = _local_search_jit(*_views(pair), T, _wrong_hypotheses(pair), th, program)
    return {k: np.asarray(v) for k, v in out.items()}


def test_local_search_recovers_a_pose_turned_off_by_twelve_degrees(pair):
    """A candidate 12° off (ICP from a grid rotation stops in such a basin): among its
    perturbed, ICP-re-aligned copies the best-scored one is closer to the truth and scores
    higher than the candidate itself."""
    vq, vr = _views(pair)
    ver = _built(vq, vr, VerifyConfig(geometric=0))
    assert ver.perturb is not None and ver.perturb_top == VerifyConfig().perturb_top
    T = np.asarray(pair.T_q2r, np.float64)
    c = (T[:3, :3] @ pair.query.T_m2c[:3, 3] + T[:3, 3])     # object centre, reference camera
    off = np.eye(4)
    off[:3, :3] = Rotation.from_rotvec(np.deg2rad(12.0) * np.array([0.0, 0.6, 0.8])).as_matrix()
    off[:3, 3] = c - off[:3, :3] @ c
    T_off = (off @ T)[None].astype(np.float32)
    gt = pair.T_q2r
    out = _local_search(pair, T_off)
    Tp, c0, cp = out["perturbed"], out["conf"], out["conf_perturbed"]
    assert Tp.shape == (6 * len(VerifyConfig().perturb_angles), 4, 4)
    assert np.all(np.isfinite(Tp))
    best = int(np.argmax(cp))
    e0 = angle_deg(T_off[0], gt)
    eb = angle_deg(Tp[best], gt)
    assert e0 == pytest.approx(12.0, abs=0.1)
    assert eb < 6.0 and float(cp[best]) > float(c0[0])


def test_pattern_search_climbs_to_the_pose_from_eight_degrees_off(pair):
    """The last stage of the local search: a candidate 8° and 1 cm off climbs the dense
    score (on its own sample of points) to within 2.5° of the truth and half the offset,
    scoring higher."""
    vq, vr = _views(pair)
    cfg = VerifyConfig(geometric=0, climb_rounds=10)
    ver = _built(vq, vr, cfg)
    assert ver.climb_top == cfg.climb_top and callable(ver.climb_check)
    assert _built(vq, vr, VerifyConfig(climb_rounds=0)).climb is None
    T = np.asarray(pair.T_q2r, np.float64)
    c = (T[:3, :3] @ pair.query.T_m2c[:3, 3] + T[:3, 3])     # object centre, reference camera
    off = np.eye(4)
    off[:3, :3] = Rotation.from_rotvec(np.deg2rad(8.0) * np.array([0.8, 0.0, 0.6])).as_matrix()
    off[:3, 3] = c - off[:3, :3] @ c + np.array([0.01, 0.0, 0.0])
    T_off = (off @ T)[None].astype(np.float32)
    gt = pair.T_q2r
    out = _local_search(pair, T_off, cfg)
    Tc, c0, cc = out["climbed"], out["conf"], out["conf_climbed"]
    assert Tc.shape == (1, 4, 4) and np.all(np.isfinite(Tc))
    assert angle_deg(T_off[0], gt) == pytest.approx(8.0, abs=0.1)
    assert angle_deg(Tc[0], gt) < 2.5
    cq = pair.query.T_m2c[:3, 3]                             # object centre, query camera
    moved = lambda T: T[:3, :3] @ cq + T[:3, 3]                      # noqa: E731
    e_start = float(np.linalg.norm(moved(T_off[0]) - moved(gt)))
    e_end = float(np.linalg.norm(moved(Tc[0]) - moved(gt)))
    print(f"object centre off by {e_start * 1000:.1f} mm -> {e_end * 1000:.1f} mm")
    assert e_start == pytest.approx(0.01, abs=1e-4) and e_end < 0.5 * e_start
    assert float(cc[0]) > float(c0[0])


def test_climbed_poses_are_accepted_by_a_fresh_sample(pair):
    """A climbed pose passes by the dense score on a third, larger sample of points: the
    true pose does, the 180°-flipped and the mirrored ones do not, and the thresholds are
    what decides (at 1 nothing passes)."""
    vq, vr = _views(pair)

    def checks(cfg):                            # of the true, flipped and mirrored poses
        return _local_search(pair, pair.T_q2r[None], cfg)["check"]

    cfg = VerifyConfig(geometric=0)
    assert cfg.check_points > cfg.num_points
    assert checks(cfg).tolist() == [True, False, False]
    n = _local_search_jit._cache_size()
    strict = VerifyConfig(geometric=0, climb_score=1.0)
    assert not checks(strict).any()
    assert _local_search_jit._cache_size() == n        # a threshold is a value, not a program
    assert _built(vq, vr, VerifyConfig(climb_rounds=0)).climb_check is None


@pytest.mark.parametrize("kw, name", [(dict(climb_top=-1), "climb_top"),
                                      (dict(climb_rounds=-1), "climb_rounds"),
                                      (dict(climb_score=1.5), "climb_score"),
                                      (dict(climb_visible=-0.1), "climb_visible"),
                                      (dict(check_points=4), "check_points"),
                                      (dict(climb_angle=0.0), "climb_angle"),
                                      (dict(climb_angle=120.0), "climb_angle"),
                                      (dict(climb_shift=0.0), "climb_shift"),
                                      (dict(climb_shift=2.0), "climb_shift")])
def test_verify_config_rejects_bad_pattern_search(kw, name):
    with pytest.raises(ValueError, match=name):
        VerifyConfig(**kw)


@pytest.mark.parametrize("kw", [dict(center_push=-0.1), dict(center_push=1.5),
                                dict(coarse_icp_iters=-1), dict(coarse_icp_dist=0.0)])
def test_verify_config_rejects_bad_coarse_stage(kw):
    name = next(iter(kw))
    with pytest.raises(ValueError, match=name):
        VerifyConfig(**kw)


def test_pushed_centres_find_the_pose_at_a_large_viewpoint_gap():
    """A mug tilted 75° out of plane: the two views see different halves, so with the plain
    centroids aligned (and the former coarse ICP, 3 steps reaching 10 tolerances) every
    geometric hypothesis is far off; with the centres pushed along the viewing rays the
    best-scored hypothesis is the pose and strong enough to stand without matches."""
    p = make_pair("mug", axis="x", angle_deg=75, hw=HW, distance=0.3, seed=0)
    vq, vr = _views(p)
    gt = p.T_q2r
    hyp_old = _hypotheses(jax.random.PRNGKey(1), vq, vr,
                          VerifyConfig(center_push=0.0, coarse_icp_iters=3, coarse_icp_dist=10.0,
                                       perturb_top=0))
    assert angle_deg(hyp_old, gt).min() > 45.0
    src = np.zeros((16, 3), np.float32)
    res, hyp, conf = _verified_ransac(jax.random.PRNGKey(1), jax.random.PRNGKey(0), src, src,
                                      np.zeros(16, bool), vq, vr, pose.RansacConfig(),
                                      VerifyConfig(perturb_top=0))
    err, conf = angle_deg(hyp, gt), np.asarray(conf)
    assert err[np.argmax(conf)] < 10.0 and conf.max() >= VerifyConfig().strong_score
    assert bool(res.valid) and angle_deg(res.T, gt) < 10.0


@pytest.mark.parametrize("kw", [dict(visible_score=0.0), dict(visible_score=1.5),
                                dict(min_visible=0.0), dict(min_visible=1.2)])
def test_verify_config_rejects_bad_visible_test(kw):
    name = next(iter(kw))
    with pytest.raises(ValueError, match=name):
        VerifyConfig(**kw)


def test_visible_point_test_accepts_a_right_pose_at_a_large_gap():
    """A box turned 125° out of plane: most points of each view are hidden in the other, so
    the true pose's confidence is below strong_score, but the points it predicts visible
    agree; the visible-point test lets it stand without matches. The box turned 180° about
    its vertical axis is strong neither way, and a floor on the predicted-visible fraction
    above this pose's (0.34) turns the test off for it."""
    p = make_pair("box", axis="x", angle_deg=125, hw=HW, distance=0.3, seed=0)
    vq, vr = _views(p)
    # the mirrored pose is scored too, as in the other tests (one program for the three), but
    # not checked
    Ts = _wrong_hypotheses(p)
    key = jax.random.PRNGKey(0)

    def scores(cfg):
        return [np.asarray(a)[:2] for a in _scores(key, vq, vr, Ts, cfg)]

    _, conf, accept, strong = scores(VerifyConfig())
    assert VerifyConfig().min_score <= conf[0] < VerifyConfig().strong_score
    assert accept[0] and strong[0] and not strong[1]
    _, _, _, s_off = scores(VerifyConfig(visible_score=None))
    _, _, _, s_floor = scores(VerifyConfig(min_visible=0.5))
    assert not s_off.any() and not s_floor.any()


def test_thresholds_as_values_give_the_results_of_thresholds_in_the_program(pair):
    """``split_thresholds``: the acceptance thresholds at fixed values in the program and as
    float32 arguments give bit-identical scores and decisions to a program with them as
    constants; one program serves every setting; bad threshold dicts are errors."""
    vq, vr = _views(pair)
    Ts = _wrong_hypotheses(pair)
    key = jax.random.PRNGKey(0)
    cfg = VerifyConfig(geometric=0, perturb_top=0, climb_rounds=0, min_score=0.2,
                       strong_score=0.3, min_visible=0.4)
    program, th = split_thresholds(cfg)
    assert set(th) == {"min_score", "strong_score", "visible_score", "min_visible",
                       "climb_score", "climb_visible", "depth_error_min_score"}
    assert all(v.dtype == np.float32 for v in th.values()) and th["min_score"] == np.float32(0.2)
    constants = jax.jit(lambda vq, vr, Ts: make_verifier(key, vq, vr, cfg).score(
        Ts, jnp.zeros(Ts.shape[0])))(vq, vr, Ts)
    values = _scores(key, vq, vr, Ts, cfg)
    for a, b in zip(constants, values):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    n = _scores_jit._cache_size()
    strict = _scores(key, vq, vr, Ts, dataclasses.replace(cfg, min_score=1.0))
    assert _scores_jit._cache_size() == n and not np.asarray(strict[2]).any()
    off, th_off = split_thresholds(dataclasses.replace(cfg, visible_score=None))
    assert off.visible_score is None and "visible_score" not in th_off
    with pytest.raises(ValueError, match=r"thresholds: got \['min_scor'\]"):
        make_verifier(key, vq, vr, program, {**th, "min_scor": np.float32(0.1)})
    with pytest.raises(ValueError, match="'visible_score' must be given exactly when"):
        make_verifier(key, vq, vr, off, th)


def test_depth_error_min_score_replaces_min_score_only_under_a_stated_depth_error(pair):
    """With ``depth_error > 0`` the acceptance floor is ``depth_error_min_score`` (None: still
    ``min_score``); exact depth keeps ``min_score``. The confidences themselves are those of
    the same tolerance either way."""
    vq, vr = _views(pair)
    Ts = jnp.asarray(_wrong_hypotheses(pair), jnp.float32)
    key = jax.random.PRNGKey(0)
    cfg = VerifyConfig(geometric=0, perturb_top=0, climb_rounds=0, min_score=1.0,
                       depth_error_min_score=0.0)

    def run(cfg, e):
        v = make_verifier(key, vq, vr, cfg, depth_error=e)
        return [np.asarray(a) for a in v.score(Ts, jnp.zeros(Ts.shape[0]))]

    _, conf, acc, _ = run(cfg, 0.03)
    assert acc.all() and (conf > 0).any()              # floor 0: every pose passes
    _, conf0, acc0, _ = run(cfg, 0.0)
    assert not acc0.any()                              # exact depth: min_score 1.0
    _, conf_n, acc_n, _ = run(dataclasses.replace(cfg, depth_error_min_score=None), 0.03)
    assert not acc_n.any()
    np.testing.assert_array_equal(conf_n, conf)
    with pytest.raises(ValueError, match="depth_error_min_score"):
        VerifyConfig(depth_error_min_score=1.5)


def test_nearest_neighbours_equal_a_float64_brute_force():
    """``_nearest`` (ICP's data association) against NumPy's float64 brute force: the same
    index for every point (random clouds have no near-ties), the squared distance to float32
    rounding, never a masked-out point, the first index on exact ties, (0, inf) with none."""
    rng = np.random.default_rng(5)
    p = rng.normal(size=(3, 40, 3)).astype(np.float32) * 0.05
    dst = rng.normal(size=(37, 3)).astype(np.float32) * 0.05           # N not a multiple of 8
    ok = rng.random(37) > 0.3
    dst[5] = dst[2]                                                   # an exact duplicate
    ok[[2, 5]] = True
    p[0, 0] = dst[2]
    near = jax.jit(_nearest)
    idx, d2 = (np.asarray(a) for a in near(p, dst, ok))
    ref = np.sum((p[..., None, :].astype(np.float64) - dst[None, None]) ** 2, -1)
    ref[..., ~ok] = np.inf
    np.testing.assert_array_equal(idx, np.argmin(ref, -1))
    np.testing.assert_allclose(d2, ref.min(-1), rtol=1e-4, atol=1e-7)
    assert ok[idx].all() and idx[0, 0] == 2
    idx, d2 = (np.asarray(a) for a in near(p, dst, np.zeros(37, bool)))
    assert (idx == 0).all() and np.isinf(d2).all()
