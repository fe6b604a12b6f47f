"""BOP pose metrics: invariants, symmetries, and agreement with a plain transcription of
the BOP toolkit formulas written independently here (loops, scipy rotations)."""

import math

import numpy as np
import pytest
import trimesh
from scipy.spatial import distance
from scipy.spatial.transform import Rotation

from singref6d_jax.data import synthetic as synth
from singref6d_jax.metrics import pose as P
from singref6d_jax.metrics.render import render_depth

HW = (48, 64)
K = synth.default_intrinsics(HW).astype(np.float64)


def _T(R, t):
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _gt_pose(seed=0, z=0.4):
    rng = np.random.default_rng(seed)
    R = Rotation.random(random_state=seed).as_matrix()
    return _T(R, [rng.uniform(-0.02, 0.02), rng.uniform(-0.02, 0.02), z])


def _perturb(T, seed, rot_deg=8.0, trans_m=0.01):
    rng = np.random.default_rng(seed + 100)
    dR = Rotation.from_rotvec(rng.normal(size=3) / math.sqrt(3) * math.radians(rot_deg))
    return _T(dR.as_matrix() @ T[:3, :3], T[:3, 3] + rng.normal(size=3) * trans_m)


def _flip(axis):
    M = np.eye(4)
    M[:3, :3] = Rotation.from_rotvec(np.pi * np.asarray(axis, float)).as_matrix()
    return M


# ----------------------------------------------------- independent BOP transcription
def ref_symmetries(disc, cont, step=0.01):
    ident = (np.eye(3), np.zeros(3))
    D = [ident] + [(np.asarray(M)[:3, :3], np.asarray(M)[:3, 3]) for M in disc]
    C = []
    for axis, off in cont:
        n = int(np.ceil(np.pi / step))
        for i in range(n):
            ang = i * 2.0 * np.pi / n
            R = Rotation.from_rotvec(np.asarray(axis) / np.linalg.norm(axis) * ang).as_matrix()
            C.append((R, np.asarray(off) - R @ np.asarray(off)))
    if not C:
        return D
    return [(Rc @ Rd, Rc @ td + tc) for (Rd, td) in D for (Rc, tc) in C]


def ref_mssd(Te, Tg, pts, syms):
    pe = (Te[:3, :3] @ pts.T).T + Te[:3, 3]
    errs = []
    for Rs, ts in syms:
        Rg = Tg[:3, :3] @ Rs
        tg = Tg[:3, :3] @ ts + Tg[:3, 3]
        errs.append(np.linalg.norm(pe - ((Rg @ pts.T).T + tg), axis=1).max())
    return min(errs)


def ref_project(pts, K, R, t):
    Pm = K @ np.hstack([R, t.reshape(3, 1)])
    h = Pm @ np.vstack([pts.T, np.ones(len(pts))])
    return (h[:2] / h[2]).T


def ref_mspd(Te, Tg, K, pts, syms):
    pe = ref_project(pts, K, Te[:3, :3], Te[:3, 3])
    errs = []
    for Rs, ts in syms:
        pg = ref_project(pts, K, Tg[:3, :3] @ Rs, Tg[:3, :3] @ ts + Tg[:3, 3])
        errs.append(np.linalg.norm(pe - pg, axis=1).max())
    return min(errs)


def ref_dist(depth, K):
    xs, ys = np.meshgrid(np.arange(depth.shape[1]), np.arange(depth.shape[0]))
    X = (xs - K[0, 2]) * depth / K[0, 0]
    Y = (ys - K[1, 2]) * depth / K[1, 1]
    return np.sqrt(X ** 2 + Y ** 2 + depth.astype(np.float64) ** 2)


def ref_vsd(d_est, d_gt, d_test, K, delta, taus, diameter):
    de, dg, dt = ref_dist(d_est, K), ref_dist(d_gt, K), ref_dist(d_test, K)
    vis_gt = np.logical_and(np.logical_or(dg - dt <= delta, dt == 0), dg > 0)
    vis_est = np.logical_and(np.logical_or(de - dt <= delta, dt == 0), de > 0)
    vis_est = np.logical_or(vis_est, np.logical_and(vis_gt, de > 0))
    inter = np.logical_and(vis_gt, vis_est)
    union = np.logical_or(vis_gt, vis_est)
    nu = union.sum()
    dists = np.abs(dg[inter] - de[inter]) / diameter
    out = []
    for tau in taus:
        if nu == 0:
            out.append(1.0)
        else:
            out.append((np.sum(dists >= tau) + nu - inter.sum()) / float(nu))
    return np.array(out)


def ref_add(Te, Tg, pts):
    return np.linalg.norm(((Te[:3, :3] @ pts.T).T + Te[:3, 3])
                          - ((Tg[:3, :3] @ pts.T).T + Tg[:3, 3]), axis=1).mean()


def ref_adi(Te, Tg, pts):
    pe = (Te[:3, :3] @ pts.T).T + Te[:3, 3]
    pg = (Tg[:3, :3] @ pts.T).T + Tg[:3, 3]
    return distance.cdist(pg, pe).min(axis=1).mean()


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def cyl():
    mesh = synth.make_object("cylinder")
    disc = [_flip([1, 0, 0])]
    cont = [([0, 0, 1], [0, 0, 0])]
    model = P.EvalModel.from_mesh(mesh, symmetries_discrete=disc,
                                  symmetries_continuous=[{"axis": a, "offset": o}
                                                         for a, o in cont])
    return mesh, model, disc, cont


@pytest.fixture(scope="module")
def mug():
    mesh = synth.make_object("mug")
    return mesh, P.EvalModel.from_mesh(mesh)


# ------------------------------------------------------------------------------ tests
def test_zero_error_at_true_pose(mug, cyl):
    for mesh, model in (mug, cyl[:2]):
        Tg = _gt_pose(1)
        e = P.pose_errors(Tg, Tg, model, K, hw=HW)
        assert e["vsd"] == [0.0] * 10
        for k in ("mssd", "mspd", "add", "adds", "re", "te"):
            assert abs(e[k]) < 1e-9, k
        s = P.summarize([e])
        assert s["ar"] == 1.0 and s["add_0.1d"] == 1.0


def test_diameter_is_max_vertex_distance(mug):
    mesh, model = mug
    V = np.asarray(mesh.vertices)
    assert np.isclose(model.diameter, distance.pdist(V).max())


def test_discrete_symmetry_gives_zero_mssd_mspd():
    box = trimesh.creation.box(extents=(0.12, 0.08, 0.06))
    syms = [_flip(a) for a in ([1, 0, 0], [0, 1, 0], [0, 0, 1])]
    model = P.EvalModel.from_mesh(box, symmetries_discrete=syms)
    Tg = _gt_pose(3)
    for S in syms:
        Te = Tg @ S
        assert P.mssd_error(Te, Tg, model.pts, model.syms) < 1e-12
        assert P.mspd_error(Te, Tg, K, model.pts, model.syms) < 1e-9
        assert P.add_error(Te, Tg, model.pts) > 0.02      # not zero without symmetries
        e = P.pose_errors(Te, Tg, model, K, hw=HW)
        assert max(e["vsd"]) < 0.02                        # same visible surface


def test_continuous_symmetry_gives_zero_mssd_mspd(cyl):
    mesh, model, _, _ = cyl
    n = int(math.ceil(math.pi / 0.01))
    assert model.syms[0].shape == (2 * n, 3, 3)           # (identity + 1 flip) x 315 steps
    Tg = _gt_pose(4)
    for k in (1, 37, 200):
        S = _T(Rotation.from_rotvec([0, 0, k * 2 * math.pi / n]).as_matrix(), [0, 0, 0])
        for Te in (Tg @ S, Tg @ S @ _flip([1, 0, 0])):
            assert P.mssd_error(Te, Tg, model.pts, model.syms) < 1e-12
            assert P.mspd_error(Te, Tg, K, model.pts, model.syms) < 1e-9
    # an arbitrary angle is within the BOP discretisation bound (0.01 x diameter)
    S = _T(Rotation.from_rotvec([0, 0, 0.123]).as_matrix(), [0, 0, 0])
    assert P.mssd_error(Tg @ S, Tg, model.pts, model.syms) < 0.01 * model.diameter


def test_continuous_symmetry_with_offset_fixes_its_axis():
    axis, off = np.array([0.0, 1.0, 1.0]), np.array([0.01, -0.02, 0.03])
    R, t = P.symmetry_transforms((), [{"axis": axis, "offset": off}])
    line = off + np.linspace(-0.1, 0.1, 5)[:, None] * axis / np.linalg.norm(axis)
    moved = np.einsum("sij,nj->sni", R, line) + t[:, None]
    np.testing.assert_allclose(moved, np.broadcast_to(line, moved.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_adds_never_exceeds_add(mug):
    _, model = mug
    for s in range(5):
        Tg = _gt_pose(s)
        Te = _perturb(Tg, s, rot_deg=30, trans_m=0.02)
        assert P.adds_error(Te, Tg, model.pts) <= P.add_error(Te, Tg, model.pts) + 1e-15


def test_mspd_scales_with_image_width(mug):
    _, model = mug
    Tg = _gt_pose(5)
    Te = _perturb(Tg, 5)
    K2 = np.diag([2.0, 2.0, 1.0]) @ K
    e1 = P.pose_errors(Te, Tg, model, K, hw=HW)
    e2 = P.pose_errors(Te, Tg, model, K2, hw=(2 * HW[0], 2 * HW[1]))
    assert np.isclose(e2["mspd"], 2 * e1["mspd"], rtol=1e-12)
    assert np.isclose(e1["mspd_640"], e1["mspd"] * 640 / HW[1])
    assert np.isclose(e2["mspd_640"], e1["mspd_640"], rtol=1e-12)


def test_vsd_of_pose_pushed_behind_is_high(mug):
    _, model = mug
    Tg = _T(np.eye(3) @ Rotation.from_euler("x", 30, degrees=True).as_matrix(), [0, 0, 0.4])
    Te = Tg.copy()
    Te[2, 3] += 0.3
    e = P.pose_errors(Te, Tg, model, K, hw=HW)
    assert min(e["vsd"]) > 0.99
    Te_small = Tg.copy()
    Te_small[2, 3] += 0.002                       # 2 mm: far below every tau x diameter
    assert max(P.pose_errors(Te_small, Tg, model, K, hw=HW)["vsd"]) < 0.05


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_agrees_with_bop_transcription(cyl, mug, seed):
    mesh_c, model_c, disc, cont = cyl
    syms_ref = ref_symmetries(disc, cont)
    R, t = model_c.syms
    assert len(syms_ref) == R.shape[0]
    for (Rr, tr), Ro, to in zip(syms_ref, R, t):
        np.testing.assert_allclose(Ro, Rr, atol=1e-12)
        np.testing.assert_allclose(to, tr, atol=1e-12)

    for mesh, model, syms in ((mesh_c, model_c, syms_ref), (mug[0], mug[1], None)):
        Tg = _gt_pose(seed)
        Te = _perturb(Tg, seed, rot_deg=12, trans_m=0.008)
        pts = model.pts
        ssyms = syms if syms is not None else [(np.eye(3), np.zeros(3))]
        assert np.isclose(P.mssd_error(Te, Tg, pts, model.syms), ref_mssd(Te, Tg, pts, ssyms),
                          rtol=1e-10, atol=1e-12)
        assert np.isclose(P.mspd_error(Te, Tg, K, pts, model.syms),
                          ref_mspd(Te, Tg, K, pts, ssyms), rtol=1e-10, atol=1e-9)
        assert np.isclose(P.add_error(Te, Tg, pts), ref_add(Te, Tg, pts), rtol=1e-12)
        assert np.isclose(P.adds_error(Te, Tg, pts), ref_adi(Te, Tg, pts), rtol=1e-10)
        # VSD with an occluder in front and a hole of missing depth in the test image
        d_gt = render_depth(mesh, Tg, K, HW)
        d_est = render_depth(mesh, Te, K, HW)
        d_test = np.where(d_gt > 0, d_gt, 0.8).astype(np.float32)
        d_test[10:20, 20:30] = 0.25                 # occluder
        d_test[30:36, 30:40] = 0.0                  # missing depth
        ours = P.vsd_from_depths(d_est, d_gt, d_test, K, model.diameter)
        ref = ref_vsd(d_est, d_gt, d_test, K, 0.015, P.VSD_TAUS, model.diameter)
        np.testing.assert_allclose(ours, ref, atol=1e-12)
        np.testing.assert_allclose(P.vsd_error(Te, Tg, mesh, K, model.diameter, d_test),
                                   ref, atol=1e-12)
        assert 0 < ref.mean() < 1                   # the case is not degenerate


def test_vsd_empty_union_is_one():
    z = np.zeros(HW, np.float32)
    np.testing.assert_array_equal(P.vsd_from_depths(z, z, z, K, 0.1), np.ones(10))


def test_recall_is_strict_and_summary_matches_hand_computation():
    np.testing.assert_array_equal(P.recall([0.05, 0.1], [0.05, 0.1, 0.2]), [0.0, 0.5, 1.0])
    d = 0.2
    good = {"vsd": [0.0] * 10, "mssd": 0.07 * d, "mspd_640": 12.0, "add_0.1d": 0.05 * d,
            "diameter": d, "re": 0.1, "te": 0.01, "valid": True}
    bad = {"vsd": [1.0] * 10, "mssd": math.inf, "mspd_640": math.inf, "add_0.1d": math.inf,
           "diameter": d, "re": math.inf, "te": math.inf, "valid": False}
    s = P.summarize([good, bad])
    # good: VSD correct at all 100 (tau, th); MSSD 0.07d correct for th >= 0.10 (9 of 10);
    # MSPD 12 px correct for th >= 15 (8 of 10); ADD 0.05d < 0.1d. bad: never.
    assert np.isclose(s["ar_vsd"], 0.5)
    assert np.isclose(s["ar_mssd"], 0.45)
    assert np.isclose(s["ar_mspd"], 0.4)
    assert np.isclose(s["ar"], (0.5 + 0.45 + 0.4) / 3)
    assert np.isclose(s["add_0.1d"], 0.5)
    assert s["count"] == 2 and s["valid_count"] == 1
    assert np.isclose(s["re_deg_mean"], math.degrees(0.1))
    empty = P.summarize([])
    assert empty["ar"] == 0.0 and empty["re_deg_mean"] is None


def test_invalid_estimate_counts_as_failure(mug):
    _, model = mug
    Tg = _gt_pose(0)
    e = P.pose_errors(None, Tg, model, K, hw=HW, valid=False)
    assert e["vsd"] == [1.0] * 10 and math.isinf(e["mssd"]) and not e["valid"]
    assert P.summarize([e])["ar"] == 0.0


def test_bad_input_raises(mug):
    _, model = mug
    with pytest.raises(ValueError, match="T_est"):
        P.add_error(np.eye(3), np.eye(4), model.pts)
    with pytest.raises(ValueError, match="pts"):
        P.mssd_error(np.eye(4), np.eye(4), np.zeros((0, 3)))
    with pytest.raises(ValueError, match="K"):
        P.mspd_error(np.eye(4), np.eye(4), np.zeros((3, 3)), model.pts)
    with pytest.raises(ValueError, match="syms"):
        P.mssd_error(np.eye(4), np.eye(4), model.pts, (np.eye(3), np.zeros(3)))
    with pytest.raises(ValueError, match="depth_est"):
        P.vsd_from_depths(np.zeros((4, 4)), np.zeros((4, 5)), np.zeros((4, 4)), K, 0.1)
    with pytest.raises(ValueError, match="diameter"):
        P.vsd_from_depths(np.zeros((4, 4)), np.zeros((4, 4)), np.zeros((4, 4)), K, -1.0)
    with pytest.raises(ValueError, match="symmetries_continuous"):
        P.symmetry_transforms((), [{"axis": [0, 0, 0], "offset": [0, 0, 0]}])
    with pytest.raises(ValueError, match="errors"):
        P.recall([float("nan")], [0.1])


def test_summarize_by_groups_records():
    d = 0.1
    ok = {"vsd": [0.0] * 10, "mssd": 0.0, "mspd_640": 0.0, "add_0.1d": 0.0, "diameter": d,
          "re": 0.0, "te": 0.0}
    ko = {"vsd": [1.0] * 10, "mssd": 1.0, "mspd_640": 100.0, "add_0.1d": 1.0, "diameter": d,
          "re": 1.0, "te": 1.0}
    out = P.summarize_by([ok, ko, ok], [0, 3, 0])
    assert list(out) == [0, 3]
    assert out[0]["ar"] == 1.0 and out[0]["count"] == 2
    assert out[3]["ar"] == 0.0 and out[3]["count"] == 1
    with pytest.raises(ValueError, match="groups"):
        P.summarize_by([ok], [0, 1])
