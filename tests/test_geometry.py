import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.spatial.transform import Rotation

from singref6d_jax import geometry as g


def _rand_T(seed):
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    return T.astype(np.float32)


K = np.array([[500.0, 0, 320.5], [0, 480.0, 240.25], [0, 0, 1]], np.float32)


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_project_backproject_roundtrip(seed):
    rng = np.random.default_rng(seed)
    uv = rng.uniform(0, 640, (50, 2)).astype(np.float32)
    z = rng.uniform(0.2, 5, 50).astype(np.float32)
    p = g.backproject_points(uv, z, K)
    uv2, z2 = g.project(p, K)
    np.testing.assert_allclose(uv2, uv, atol=2e-3)
    np.testing.assert_allclose(z2, z, rtol=1e-6)
    # the explicit pinhole formula, written independently
    np.testing.assert_allclose(p[:, 0], (uv[:, 0] - K[0, 2]) / K[0, 0] * z, rtol=1e-5, atol=1e-6)


def test_backproject_depth_matches_points_and_batches():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 2, (2, 5, 7)).astype(np.float32)
    Ks = np.stack([K, K * np.array([[2, 1, 1], [1, 2, 1], [1, 1, 1]], np.float32)])
    P = g.backproject_depth(depth, Ks)
    assert P.shape == (2, 5, 7, 3)
    # pixel (row 3, col 4) of the second image
    p = g.backproject_points(np.array([[4.0, 3.0]]), depth[1, 3:4, 4], Ks[1])
    np.testing.assert_allclose(P[1, 3, 4], p[0], rtol=1e-6)


def test_se3_inverse_compose():
    T = np.stack([_rand_T(s) for s in range(4)])
    I = g.se3_compose(T, g.se3_inverse(T))
    np.testing.assert_allclose(I, np.broadcast_to(np.eye(4), I.shape), atol=1e-5)
    np.testing.assert_allclose(g.se3_inverse(T), np.linalg.inv(T), atol=1e-5)


def test_rotation_error_known_angles_and_pi():
    for ang in [0.0, 1e-3, 0.3, 1.0, 2.5, np.pi]:
        R = Rotation.from_rotvec([0, ang, 0]).as_matrix().astype(np.float32)
        err = float(g.rotation_error(R, np.eye(3, dtype=np.float32)))
        assert abs(err - ang) < 2e-3 if ang > 1e-2 else err < 2e-3, (ang, err)
    # batched and symmetric
    Ra, Rb = Rotation.random(5, random_state=1).as_matrix(), Rotation.random(5, random_state=2).as_matrix()
    e1 = g.rotation_error(Ra.astype(np.float32), Rb.astype(np.float32))
    e2 = g.rotation_error(Rb.astype(np.float32), Ra.astype(np.float32))
    ref = np.linalg.norm(Rotation.from_matrix(Ra.transpose(0, 2, 1) @ Rb).as_rotvec(), axis=-1)
    np.testing.assert_allclose(e1, ref, atol=1e-4)
    np.testing.assert_allclose(e1, e2, atol=1e-5)


def test_translation_error():
    a, b = _rand_T(1), _rand_T(2)
    assert abs(float(g.translation_error(a, b)) - np.linalg.norm(a[:3, 3] - b[:3, 3])) < 1e-6


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000))
def test_compose_query_pose_paper_identity(seed):
    """T_q^-1 = T_r^-1 T_q2r (the paper's equation) and P_r = T_q2r P_q on object points."""
    T_q, T_r = _rand_T(seed), _rand_T(seed + 1)
    T_q2r = np.asarray(g.relative_pose(T_q, T_r))
    P_g = np.random.default_rng(seed).normal(size=(10, 3)).astype(np.float32)
    P_q = np.asarray(g.transform_points(T_q, P_g))
    P_r = np.asarray(g.transform_points(T_r, P_g))
    np.testing.assert_allclose(np.asarray(g.transform_points(T_q2r, P_q)), P_r, atol=1e-4)
    T_est = g.compose_query_pose(T_q2r, T_r)
    np.testing.assert_allclose(T_est, T_q, atol=1e-4)
    np.testing.assert_allclose(np.linalg.inv(T_q), np.linalg.inv(T_r) @ T_q2r, atol=1e-4)


def test_crop_intrinsics_maps_pixels():
    box = np.array([100.0, 50.0, 300.0, 250.0], np.float32)
    Kc = np.asarray(g.crop_intrinsics(K, box, (256, 256)))
    p = np.array([[0.1, -0.05, 1.2]], np.float32)
    uv, _ = g.project(p, K)
    uvc, _ = g.project(p, Kc)
    s = 256 / 200.0
    # crop pixel k's centre is the source point x0 + (k + 0.5) / s  =>  k = (u - x0) s - 0.5
    np.testing.assert_allclose(uvc[0], (uv[0] - box[:2]) * s - 0.5, atol=1e-3)
    # the whole image at scale 1 is the identity
    Kf = np.asarray(g.crop_intrinsics(K, np.array([-0.5, -0.5, 639.5, 479.5], np.float32), (480, 640)))
    np.testing.assert_allclose(Kf, K, atol=1e-4)


def test_jit_and_bad_intrinsics():
    f = jax.jit(g.backproject_depth)
    assert f(jnp.ones((3, 4)), K).shape == (3, 4, 3)
    with pytest.raises(ValueError, match="K"):
        g.check_intrinsics(np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"\[\.\.\., 3, 3\]"):
        g.check_intrinsics(np.eye(4))
    with pytest.raises(ValueError, match="non-finite"):
        g.check_intrinsics(np.full((3, 3), np.nan))


# ------------------------------------------------------------- rigid inputs (issue #13)
def _bad_K(kind):
    k = K.astype(np.float64).copy()
    if kind == "neg_fx":
        k[0, 0] = -500.0
    elif kind == "neg_fy":
        k[1, 1] = -480.0
    elif kind == "last_row":
        k[2] = [0.0, 0.5, 1.0]
    elif kind == "nan":
        k[0, 2] = np.nan
    elif kind == "inf":
        k[1, 2] = np.inf
    return k


@pytest.mark.parametrize("kind, msg", [
    ("neg_fx", r"K_query\[1\]: got fx = K\[0, 0\] = -500, expected a positive focal length"),
    ("neg_fy", r"K_query\[1\]: got fy = K\[1, 1\] = -480, expected a positive focal length"),
    ("last_row", r"K_query\[1\]: got last row \[0, 0\.5, 1\], expected \[0, 0, 1\]"),
    ("nan", r"K_query\[1\]: got a non-finite entry \(K_query\[1\]\[0, 2\] = nan\), expected "
            r"finite intrinsics"),
    ("inf", r"K_query\[1\]: got a non-finite entry .*= inf"),
])
def test_check_intrinsics_rejects_non_pinhole(kind, msg):
    bad = np.stack([K, _bad_K(kind), K])             # batch: the index of the bad one is named
    with pytest.raises(ValueError, match=msg):
        g.check_intrinsics(bad, "K_query")
    with pytest.raises(ValueError, match=r"^K: got "):  # unbatched: no index
        g.check_intrinsics(_bad_K(kind))


def test_check_intrinsics_accepts_pinhole_and_returns_float32():
    out = g.check_intrinsics(np.stack([K, K]).astype(np.float64), "K_ref")
    assert out.dtype == np.float32 and out.shape == (2, 3, 3)
    skew = K.copy()
    skew[0, 1] = 0.5                                  # skew is allowed
    g.check_intrinsics(skew)
    Ki = np.round(K).astype(np.int64)                 # integer K is accepted as float32
    np.testing.assert_array_equal(g.check_intrinsics(Ki), Ki.astype(np.float32))


def _bad_T(kind):
    T = _rand_T(3).astype(np.float64)
    if kind == "scaled":
        T[:3, :3] *= 2.0
    elif kind == "reflection":
        T[:3, :3] = T[:3, :3] @ np.diag([1.0, 1.0, -1.0])
    elif kind == "bottom_row":
        T[3] = [1.0, 1.0, 1.0, 1.0]
    elif kind == "nan":
        T[1, 3] = np.nan
    elif kind == "sheared":
        T[0, 1] += 1e-3
    return T


@pytest.mark.parametrize("kind, msg", [
    ("scaled", r"T_ref\[2\]: got a rotation block that is not orthonormal \(max \|R\^T R - I\| "
               r"= 3(\.0+\d*)?, det\(R\) = 8(\.0+\d*)?\), expected a rotation matrix"),
    ("reflection", r"T_ref\[2\]: got a reflection \(det\(R\) = -1(\.0+\d*)?\), expected a "
                   r"proper rotation with det\(R\) = \+1"),
    ("bottom_row", r"T_ref\[2\]: got bottom row \[1, 1, 1, 1\], expected \[0, 0, 0, 1\]"),
    ("nan", r"T_ref\[2\]: got a non-finite entry \(T_ref\[2\]\[1, 3\] = nan\)"),
    ("sheared", r"T_ref\[2\]: got a rotation block that is not orthonormal \(max \|R\^T R - "
                r"I\| = 0\.00"),
])
def test_check_rigid_pose_rejects_non_rigid(kind, msg):
    bad = np.stack([_rand_T(0), _rand_T(1), _bad_T(kind)])
    with pytest.raises(ValueError, match=msg):
        g.check_rigid_pose(bad, "T_ref")
    with pytest.raises(ValueError, match=r"^T: got "):
        g.check_rigid_pose(_bad_T(kind))
    # nested batch dims: the full index is named
    with pytest.raises(ValueError, match=r"T_ref\[1, 0\]"):
        g.check_rigid_pose(np.stack([bad[:2], np.stack([_bad_T(kind), bad[0]])]), "T_ref")


def test_check_rigid_pose_shape_and_tolerance():
    with pytest.raises(ValueError, match=r"T_ref: got shape \(3, 4\), expected \[\.\.\., 4, 4\]"):
        g.check_rigid_pose(np.eye(4)[:3], "T_ref")
    with pytest.raises(ValueError, match="tol"):
        g.check_rigid_pose(np.eye(4), tol=0.0)
    T = _bad_T("sheared")                             # deviation 1e-3: a looser tolerance passes
    assert g.check_rigid_pose(T, tol=1e-2).dtype == np.float32


@settings(max_examples=200, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0, allow_nan=False), min_size=4, max_size=4),
       st.lists(st.floats(-10.0, 10.0, allow_nan=False), min_size=3, max_size=3))
def test_check_rigid_pose_accepts_float32_rotations(q, t):
    # a rotation from a random quaternion, rounded to float32: no false alarm at tol 1e-4
    q = np.asarray(q, np.float64)
    if np.linalg.norm(q) < 1e-3:
        q = np.array([0.0, 0.0, 0.0, 1.0])
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()
    T[:3, 3] = t
    out = g.check_rigid_pose(T.astype(np.float32), "T_ref")
    assert out.dtype == np.float32
    np.testing.assert_allclose(out, T, atol=1e-5)
    # ... while the same rotation scaled by 1 + 1e-3 or mirrored is rejected
    S = T.copy()
    S[:3, :3] *= 1.001
    with pytest.raises(ValueError, match="not orthonormal"):
        g.check_rigid_pose(S.astype(np.float32), "T_ref")
    S[:3, :3] = -T[:3, :3]
    with pytest.raises(ValueError, match="reflection"):
        g.check_rigid_pose(S.astype(np.float32), "T_ref")


# ------------------------------------------------------------- shape checks (issue #16)
E3, E4 = np.eye(3, dtype=np.float32), np.eye(4, dtype=np.float32)
PTS = np.ones((5, 3), np.float32)
UV = np.ones((5, 2), np.float32)
Z = np.ones(5, np.float32)
BOX = np.array([0.0, 0.0, 10.0, 10.0], np.float32)
D2 = np.ones((4, 6), np.float32)
# (function, args, argument named, got shape, expected shape) -- one wrong shape each
WRONG = [
    (g.rotation_error, (np.eye(2), np.eye(2)), "R_est", (2, 2),
     r"\[\.\.\., 3, 3\] or \[\.\.\., 4, 4\]"),
    (g.rotation_error, (E3, np.eye(4)[:3]), "R_gt", (3, 4), r"\[\.\.\., 3, 3\] or \[\.\.\., 4, 4\]"),
    (g.se3_inverse, (2 * np.eye(3),), "T", (3, 3), r"\[\.\.\., 4, 4\]"),
    (g.backproject_depth, (np.ones(5), K), "depth", (5,), r"\[\.\.\., H, W\]"),
    (g.backproject_depth, (D2, K[:2]), "K", (2, 3), r"\[\.\.\., 3, 3\]"),
    (g.backproject_points, (PTS, Z, K), "uv", (5, 3), r"\[\.\.\., N, 2\]"),
    (g.backproject_points, (UV, np.float32(1.0), K), "z", (), r"\[\.\.\., N\]"),
    (g.backproject_points, (UV, Z, E4), "K", (4, 4), r"\[\.\.\., 3, 3\]"),
    (g.project, (UV, K), "points", (5, 2), r"\[\.\.\., N, 3\]"),
    (g.project, (PTS, K[0]), "K", (3,), r"\[\.\.\., 3, 3\]"),
    (g.transform_points, (E3, PTS), "T", (3, 3), r"\[\.\.\., 4, 4\]"),
    (g.transform_points, (E4, Z), "points", (5,), r"\[\.\.\., N, 3\]"),
    (g.se3, (np.eye(2), np.zeros(3)), "R", (2, 2), r"\[\.\.\., 3, 3\]"),
    (g.se3, (E3, np.zeros(4)), "t", (4,), r"\[\.\.\., 3\]"),
    (g.se3_compose, (E3, E4), "A", (3, 3), r"\[\.\.\., 4, 4\]"),
    (g.se3_compose, (E4, np.ones(4)), "B", (4,), r"\[\.\.\., 4, 4\]"),
    (g.translation_error, (np.zeros(2), np.zeros(3)), "T_est", (2,),
     r"\[\.\.\., 4, 4\] or \[\.\.\., 3\]"),
    (g.translation_error, (E4, np.eye(3, 4)), "T_gt", (3, 4), r"\[\.\.\., 4, 4\] or \[\.\.\., 3\]"),
    (g.compose_query_pose, (E3, E4), "T_q2r", (3, 3), r"\[\.\.\., 4, 4\]"),
    (g.compose_query_pose, (E4, np.ones((2, 4, 3))), "T_ref", (2, 4, 3), r"\[\.\.\., 4, 4\]"),
    (g.relative_pose, (np.ones(16), E4), "T_query", (16,), r"\[\.\.\., 4, 4\]"),
    (g.relative_pose, (E4, E3), "T_ref", (3, 3), r"\[\.\.\., 4, 4\]"),
    (g.crop_intrinsics, (E4, BOX, (8, 8)), "K", (4, 4), r"\[\.\.\., 3, 3\]"),
    (g.crop_intrinsics, (K, BOX[:3], (8, 8)), "box", (3,), r"\[\.\.\., 4\]"),
]


@pytest.mark.parametrize("fn, args, name, shape, expected", WRONG,
                         ids=[f"{w[0].__name__}-{w[2]}" for w in WRONG])
def test_every_public_function_rejects_a_wrong_shape_eager_and_jit(fn, args, name, shape,
                                                                    expected):
    msg = rf"^{name}: got shape {re.escape(str(shape))}, expected {expected}"
    with pytest.raises(ValueError, match=msg):
        fn(*args)
    # shapes are static: the same error at trace time under jit (nothing computed)
    static = tuple(i for i, a in enumerate(args) if isinstance(a, tuple))  # out_hw
    with pytest.raises(ValueError, match=msg):
        jax.jit(fn, static_argnums=static)(
            *[a if i in static else jnp.asarray(a) for i, a in enumerate(args)])


@pytest.mark.parametrize("fn, args, names", [
    (g.se3_compose, (np.tile(E4, (2, 1, 1)), np.tile(E4, (3, 1, 1))), "A, B"),
    (g.rotation_error, (np.tile(E3, (2, 1, 1)), np.tile(E3, (3, 1, 1))), "R_est, R_gt"),
    (g.backproject_points, (np.ones((2, 5, 2)), np.ones((3, 5)), K), "uv, z, K"),
    (g.backproject_depth, (np.ones((2, 4, 6)), np.tile(K, (3, 1, 1))), "depth, K"),
    (g.transform_points, (np.tile(E4, (2, 1, 1)), np.ones((3, 5, 3))), "T, points"),
    (g.se3, (np.tile(E3, (2, 1, 1)), np.zeros((3, 3))), "R, t"),
])
def test_batch_dimensions_that_do_not_broadcast_name_every_argument(fn, args, names):
    with pytest.raises(ValueError, match=rf"^{names}: got shapes .*expected leading \(batch\) "
                                         "dimensions that broadcast"):
        fn(*args)
    with pytest.raises(ValueError, match=rf"^{names}: got shapes"):
        jax.jit(fn)(*args)


def test_crop_intrinsics_shape_and_out_hw_checks():
    with pytest.raises(ValueError, match=r"^K: got shape \(4, 4\), expected \[\.\.\., 3, 3\]"):
        g.crop_intrinsics(E4, BOX, (8, 8))
    with pytest.raises(ValueError, match=r"^box: got shape \(3,\), expected \[\.\.\., 4\]"):
        jax.jit(g.crop_intrinsics, static_argnums=2)(K, BOX[:3], (8, 8))
    for bad in ((8,), (0, 8), (8.5, 8), "88", None):
        with pytest.raises(ValueError, match=r"^out_hw: got .*expected \(H, W\) positive ints"):
            g.crop_intrinsics(K, BOX, bad)
    # a batch of boxes against one K broadcasts (it used to fail inside .at[].set)
    Kb = np.asarray(g.crop_intrinsics(K, np.stack([BOX, 2 * BOX]), (10, 10)))
    assert Kb.shape == (2, 3, 3)
    np.testing.assert_allclose(Kb[0, 0, 0], K[0, 0] * 10 / 10.0, rtol=1e-6)
    np.testing.assert_allclose(Kb[1, 0, 0], K[0, 0] * 10 / 20.0, rtol=1e-6)


def test_dtype_checks_and_valid_shapes_still_accepted():
    with pytest.raises(ValueError, match=r"^T: got dtype complex64, expected a real"):
        g.se3_inverse(E4.astype(np.complex64))
    # integer input is accepted (as float32); 4x4 poses in rotation_error; [3] vectors in
    # translation_error; a single K broadcasts over a batch of depth maps
    assert float(g.rotation_error(np.eye(4, dtype=np.int32), E4)) < 1e-6
    assert float(g.translation_error(np.array([3.0, 4.0, 0.0]), np.zeros(3))) == pytest.approx(5.0)
    assert g.backproject_depth(np.ones((2, 4, 6)), K).shape == (2, 4, 6, 3)
    assert g.backproject_depth(D2, np.tile(K, (2, 1, 1))).shape == (2, 4, 6, 3)


def test_so3_exp_matches_rodrigues_and_is_smooth_at_zero():
    from scipy.spatial.transform import Rotation

    from singref6d_jax.geometry import so3_exp

    rng = np.random.default_rng(0)
    w = np.r_[rng.normal(size=(16, 3)), [[0.0, 0.0, 0.0], [1e-5, -2e-5, 3e-6], [0, 0, np.pi]]]
    R = np.asarray(jax.jit(so3_exp)(w.astype(np.float32)))
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=2e-6)
    # finite derivatives at 0 (the refinement's Levenberg-Marquardt differentiates there)
    J = np.asarray(jax.jit(jax.jacfwd(so3_exp))(np.zeros(3, np.float32)))
    assert np.all(np.isfinite(J))
    np.testing.assert_allclose(J[:, :, 2], [[0, -1, 0], [1, 0, 0], [0, 0, 0]], atol=1e-6)
