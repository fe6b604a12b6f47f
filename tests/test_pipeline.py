"""infer / encode_reference: the whole pipeline on small random models and synthetic pairs."""
import dataclasses

import jax
import numpy as np
import pytest

from singref6d_jax import pipeline as pl
from singref6d_jax.data.synthetic import make_pair
from singref6d_jax.models import depth_anything as dav2
from singref6d_jax.models import singref_depth as sd
from singref6d_jax.models.loftr import loftr
from singref6d_jax.pipeline import PipelineConfig, encode_reference, infer
from testing import configs
from testing.problems import angle_deg, pair_batch as _batch

TINY_DAV2 = configs.TINY_DAV2
TINY_LOFTR = dataclasses.replace(configs.TINY_LOFTR, threshold=0.0)
HW = (96, 128)
# the default pipeline with oracle depth: its verified pose stage is the costliest program
# of this file to compile and to run (~4 CPU-seconds a call on this 2-core machine)
ORACLE = PipelineConfig(depth="oracle", matcher="sift", crop_size=128)


@pytest.fixture(scope="module")
def pairs():
    return [make_pair("box", angle_deg=25, hw=HW, distance=0.25, seed=s) for s in (0, 1)]


@pytest.fixture(scope="module")
def learned():
    # the narrow scalers of the other small-model tests: zero-initialised, they are the
    # identity whatever their width, and narrow ones compile and run in a fraction of the time
    mcfg = sd.SingRefDepthConfig(depth=TINY_DAV2, scaler=configs.TINY_SCALER)
    p = sd.init(jax.random.PRNGKey(0), mcfg)
    params = {"depth": p["depth"], "scaler": p["scaler"],
              "matcher": loftr.init(jax.random.PRNGKey(1), TINY_LOFTR)}
    # the dense check stays on; the geometric hypotheses and the local search (tested in
    # test_verify.py and by the oracle pipelines here) are off: they are most of the
    # program's compile and run time, and random-weight matches give them nothing to do
    cfg = PipelineConfig(depth="learned", matcher="loftr", depth_model=mcfg, loftr=TINY_LOFTR,
                         crop_size=64, verify=configs.FAST_VERIFY)
    return params, cfg


@pytest.fixture(scope="module")
def oracle(pairs):
    """The batch of the two pairs and ``ORACLE``'s result on it: one run that several tests
    read (the tests check results on the host, in NumPy: indexing a device array runs an
    eager op, a small program compiled per shape)."""
    b = _batch(pairs)
    return b, jax.device_get(infer(None, b, ORACLE))


@pytest.fixture(scope="module")
def learned_run(pairs, learned):
    """The batch of the two pairs without depth, the learned pipeline's result on it (one run
    that several tests read) and the programs compiled before and after it."""
    params, cfg = learned
    b = _batch(pairs, depth=False)
    n0 = _program_counts()
    out = jax.device_get(infer(params, b, cfg))
    return b, out, n0, _program_counts()


def test_oracle_sift_recovers_pose(pairs, oracle):
    out = oracle[1]
    assert out["T_query"].shape == (2, 4, 4) and out["valid"].all()
    gt = np.stack([p.query.T_m2c for p in pairs])
    assert np.all(angle_deg(out["T_query"], gt) < 3.0)
    assert np.all(np.linalg.norm(out["T_query"][:, :3, 3] - gt[:, :3, 3], axis=-1) < 0.01)
    # matches are reported in full-image pixels and lie in the masks
    m = out["matches"]
    for b in range(2):
        k0 = np.round(m.kpts0[b][m.valid[b]]).astype(int)
        assert pairs[b].query.mask[k0[:, 1], k0[:, 0]].mean() > 0.95


def _program_counts():
    """Compiled programs of the pipeline's stages: encoding, LoFTR matching, pose."""
    return np.array([pl._encode_jit._cache_size(), pl._match_jit._cache_size(),
                     pl._pose_jit._cache_size()])


def test_learned_loftr_compiles_once_per_shape_and_never_nan(pairs, learned, learned_run):
    params, cfg = learned
    b, out, n0, n1 = learned_run
    out2 = infer(params, {**b, "key": jax.random.PRNGKey(0)}, cfg)
    # at most one program per stage (none where an earlier test compiled it): the query and
    # the reference, of one frame size, run one encoding program; a second call none
    assert np.all(n1 - n0 <= 1) and np.array_equal(_program_counts(), n1)
    assert out["depth_query"].shape == (2, 64, 64) and out["matches"].kpts0.shape == (2, 64, 2)
    assert np.all(np.isfinite(out["T_query"]))
    dq = out["depth_query"]                        # 0 only where the crop leaves the image
    inside = _crop_of(np.ones(b["query_rgb"].shape[:3], np.float32), b, "query", cfg) > 0
    assert np.all(dq[inside] > 0) and np.all(dq[~inside] == 0) and inside.mean() > 0.5
    np.testing.assert_array_equal(out["T_query"], np.asarray(out2["T_query"]))
    v = out["matches"].valid
    assert v.any()                                       # threshold 0: random weights match
    for i in range(2):                                   # every match inside both masks
        k0 = np.round(out["matches"].kpts0[i][v[i]]).astype(int)
        k1 = np.round(out["matches"].kpts1[i][v[i]]).astype(int)
        assert pairs[i].query.mask[k0[:, 1], k0[:, 0]].all()
        assert pairs[i].ref.mask[k1[:, 1], k1[:, 0]].all()


def test_reference_cache_equals_uncached(pairs, learned, learned_run):
    params, cfg = learned
    b, full = learned_run[:2]
    q = {k: v for k, v in b.items() if not k.startswith("ref_") and k != "K_ref"}
    refs = {k: b[k] for k in ("ref_rgb", "ref_mask", "K_ref")}
    two = encode_reference(params, refs, cfg)
    cached = jax.device_get(infer(params, q, cfg, ref_cache=two))
    keys = ("T_query", "T_q2r", "valid", "num_inliers", "inliers", "depth_query", "depth_ref")
    for k in keys:                                        # exactly equal
        np.testing.assert_array_equal(cached[k], full[k], err_msg=k)
    for a, c in zip(full["matches"], cached["matches"]):
        np.testing.assert_array_equal(a, c)
    # one reference (a batch-1 cache: pair 0's) serving both queries; it is broadcast
    # outside the jit, so this runs the uncached batch's program: no compile, the same bits.
    # (sliced on the host: slicing a device array runs an eager op compiled per array shape)
    one = jax.tree_util.tree_map(lambda a: jax.device_put(np.asarray(a)[:1]), two)
    same = _batch([pairs[0], pairs[0]], depth=False)
    qs = {k: v for k, v in same.items() if not k.startswith("ref_") and k != "K_ref"}
    n = _program_counts()
    served = jax.device_get(infer(params, qs, cfg, ref_cache=one))
    assert np.array_equal(_program_counts(), n)
    for k in ("depth_ref", "T_query", "valid", "confidence"):
        for i in range(2):
            np.testing.assert_array_equal(served[k][i], full[k][0], err_msg=f"{k}[{i}]")
    # batch 2 cannot serve 3
    q3 = {k: (np.concatenate([v, v[:1]]) if k != "key" else v) for k, v in qs.items()}
    with pytest.raises(ValueError, match="ref_cache: got batch 2, expected 1 or 3"):
        infer(params, q3, cfg, ref_cache=two)


def test_bad_input_and_invalid_pairs(learned, learned_run, oracle):
    cfg, b = ORACLE, oracle[0]
    with pytest.raises(ValueError, match="query_mask"):
        infer(None, {k: v for k, v in b.items() if k != "query_mask"}, cfg)
    with pytest.raises(ValueError, match="ref_rgb.*batch"):
        infer(None, {**b, "ref_rgb": b["ref_rgb"][:1]}, cfg)
    with pytest.raises(ValueError, match="K_query"):
        infer(None, {**b, "K_query": np.zeros((2, 3, 3), np.float32)}, cfg)
    with pytest.raises(ValueError, match="query_rgb.*uint8"):
        infer(None, {**b, "query_rgb": b["query_rgb"].astype(np.float32)}, cfg)
    with pytest.raises(ValueError, match="query_depth"):
        infer(None, {k: v for k, v in b.items() if k != "query_depth"}, cfg)
    with pytest.raises(ValueError, match="depth_model"):
        PipelineConfig(depth="learned", matcher="sift")
    # all-false mask in pair 0, non-finite depth in pair 1: valid=False, finite poses
    qm = b["query_mask"].copy()
    qm[0] = False
    qd = b["query_depth"].copy()
    qd[1] = np.nan
    out = jax.device_get(infer(None, {**b, "query_mask": qm, "query_depth": qd}, cfg))
    assert not out["valid"].any()
    from singref6d_jax.status import status_names
    assert status_names(out["status"]) == ["empty_mask", "no_depth_at_matches"]
    assert int(out["matches"].valid[1].sum()) >= 3    # matches, but no depth
    assert np.all(np.isfinite(out["T_query"]))
    np.testing.assert_array_equal(out["T_query"], b["T_ref"])
    params, lcfg = learned
    out = jax.device_get(infer(params, {**learned_run[0], "query_mask": qm}, lcfg))
    assert not bool(out["valid"][0]) and np.all(np.isfinite(out["T_query"]))


def _crop_of(full, b, side, cfg):
    """Crop a full-frame map the way the pipeline crops (roi.crop_view, nearest)."""
    from singref6d_jax.roi import crop_view

    K = b["K_query" if side == "query" else "K_ref"]
    return np.stack([np.asarray(crop_view(b[f"{side}_rgb"][i], b[f"{side}_mask"][i], K[i],
                                          full[i], out_hw=(cfg.crop_size,) * 2,
                                          margin=cfg.crop_margin).depth)
                     for i in range(len(full))])


def test_learned_depth_runs_on_the_full_frame_then_crops(learned, learned_run):
    """Depth is predicted on the whole frame (the paper's order) and then cropped: the crop
    depth equals cropping ``predict_depth`` of the full frame (to float32 rounding: the two
    are separately compiled programs), and it changes when pixels outside the crop change
    (the model sees the context; by far more than the rounding)."""
    params, cfg = learned
    b, out = learned_run[:2]
    dp = {"depth": params["depth"], "scaler": params["scaler"]}
    for side in ("query", "ref"):
        full = np.asarray(sd.predict_depth(dp, cfg.depth_model, b[f"{side}_rgb"]))
        np.testing.assert_allclose(out[f"depth_{side}"], _crop_of(full, b, side, cfg),
                                   rtol=2e-6, atol=0, err_msg=side)
    # repaint everything outside the query crop box: the crop's pixels are unchanged, its
    # depth is not
    box = out["box_query"]
    rgb = b["query_rgb"].copy()
    H, W = rgb.shape[1:3]
    vv, uu = np.mgrid[0:H, 0:W]
    for i in range(len(rgb)):
        x0, y0, x1, y1 = box[i]
        outside = (uu < np.floor(x0) - 1) | (uu > np.ceil(x1) + 1) | (vv < np.floor(y0) - 1) \
            | (vv > np.ceil(y1) + 1)
        assert outside.any()
        rgb[i][outside] = 255 - rgb[i][outside]
    out2 = jax.device_get(infer(params, {**b, "query_rgb": rgb}, cfg))
    np.testing.assert_array_equal(out2["box_query"], box)
    d1, d2 = out["depth_query"], out2["depth_query"]
    assert np.abs(d1 - d2).max() > 1e-4 * np.abs(d1).max()
    np.testing.assert_array_equal(out2["depth_ref"], out["depth_ref"])


def test_training_and_inference_share_the_depth_preprocessing(learned, learned_run):
    """scripts/train.py's model (``train.singref_model``) and infer compute the same full-frame
    depth: one preprocessing function, not two."""
    from singref6d_jax import train

    params, cfg = learned
    b, out = learned_run[:2]
    spec = train.singref_model(cfg.depth_model, jax.random.PRNGKey(0),
                               depth_params=params["depth"])
    spec_params = {**spec.params, "scaler": params["scaler"]}
    full = np.asarray(spec.apply(spec_params, b["query_rgb"]))
    assert full.shape == b["query_rgb"].shape[:3]
    np.testing.assert_allclose(out["depth_query"], _crop_of(full, b, "query", cfg),
                               rtol=2e-6, atol=0)          # two programs: float32 rounding


def test_query_and_reference_of_different_sizes_compile_once(learned, learned_run):
    """Query and reference frames may differ in size. Each side is encoded by the program of
    its frame shape into crop-sized features, so matching and pose are the programs of the
    crop size whatever the frames': a new reference size compiles one reference encoding and
    nothing else."""
    params, cfg = learned
    b = dict(learned_run[0])    # 96 x 128 query and reference, whose programs learned_run ran
    r = [make_pair("box", angle_deg=20, hw=(80, 112), distance=0.25, seed=s) for s in (3, 4)]
    rb = _batch(r, depth=False)
    b.update({k: rb[k] for k in ("ref_rgb", "ref_mask", "K_ref", "T_ref")})
    n = _program_counts()
    out = infer(params, b, cfg)
    infer(params, {**b, "key": jax.random.PRNGKey(3)}, cfg)
    # the 80x112 reference encoding; the crop-sized matching and pose programs are the 96x128
    # batch's
    assert np.array_equal(_program_counts() - n, [1, 0, 0])
    assert out["depth_ref"].shape == (2, cfg.crop_size, cfg.crop_size)
    assert np.all(np.isfinite(np.asarray(out["T_query"])))


def test_threshold_and_pose_stage_changes_reuse_compiled_programs(oracle):
    """Pipelines that differ only in the verification's acceptance thresholds run one
    compiled pose program (the thresholds are passed as values), and the thresholds take
    effect; pipelines that differ only in their pose stage share the encoding programs."""
    from singref6d_jax.pose import RansacConfig
    from singref6d_jax.status import status_names

    cfg, (b, base) = ORACLE, oracle       # the fixture compiled the pose program
    n_pose, n_enc = pl._pose_jit._cache_size(), pl._encode_jit._cache_size()
    strict = infer(None, b, cfg.replace(verify=dataclasses.replace(cfg.verify, min_score=0.99)))
    assert pl._pose_jit._cache_size() == n_pose and pl._encode_jit._cache_size() == n_enc
    assert base["valid"].all() and not np.asarray(strict["valid"]).any()
    assert status_names(strict["status"]) == ["rejected_by_verification"] * 2
    refs = {k: b[k] for k in ("ref_rgb", "ref_mask", "K_ref", "ref_depth")}
    other = cfg.replace(verify=None, ransac=RansacConfig(num_hypotheses=64),
                        sift=dataclasses.replace(cfg.sift, ratio=0.7))
    e1, e2 = encode_reference(None, refs, cfg), encode_reference(None, refs, other)
    assert pl._encode_jit._cache_size() == n_enc
    for k in e1:
        np.testing.assert_array_equal(np.asarray(e1[k]), np.asarray(e2[k]), err_msg=k)


def _non_rigid(T):
    """The issue's non-rigid poses: rotation scaled x2, a reflection, a bottom row of ones."""
    scaled, refl, row = T.copy(), T.copy(), T.copy()
    scaled[0, :3, :3] *= 2
    refl[0, :3, 0] *= -1
    row[0, 3] = 1.0
    return {"not orthonormal": scaled, "reflection": refl, "bottom row": row}


def test_non_rigid_T_ref_and_bad_intrinsics_are_errors(pairs, learned):
    cfg = PipelineConfig(depth="oracle", matcher="sift", crop_size=64)
    b = _batch(pairs)
    for why, T in _non_rigid(b["T_ref"]).items():
        with pytest.raises(ValueError, match=rf"T_ref\[0\].*{why}"):
            infer(None, {**b, "T_ref": T}, cfg)
    K = b["K_query"].copy()
    K[1, 0, 0] *= -1
    with pytest.raises(ValueError, match=r"K_query\[1\].*fx"):
        infer(None, {**b, "K_query": K}, cfg)
    both = {**b, "K_query": K, "K_ref": K.copy()}
    with pytest.raises(ValueError, match="K_query"):
        infer(None, both, cfg)
    K2 = b["K_ref"].copy()
    K2[0, 2] = [0, 0, 2]
    with pytest.raises(ValueError, match=r"K_ref\[0\].*last row"):
        infer(None, {**b, "K_ref": K2}, cfg)
    # the reference-cache path checks T_ref too
    params, lcfg = learned
    lb = _batch(pairs, depth=False)
    cache = encode_reference(params, {k: lb[k] for k in ("ref_rgb", "ref_mask", "K_ref")}, lcfg)
    q = {k: v for k, v in lb.items() if not k.startswith("ref_") and k != "K_ref"}
    for why, T in _non_rigid(lb["T_ref"]).items():
        with pytest.raises(ValueError, match=rf"T_ref\[0\].*{why}"):
            infer(params, {**q, "T_ref": T}, lcfg, ref_cache=cache)


def test_every_pair_has_a_status_and_a_confidence(oracle):
    from singref6d_jax.status import EMPTY_MASK, OK, status_names

    cfg, b = ORACLE, oracle[0]
    qm = b["query_mask"].copy()
    qm[1] = False
    out = jax.device_get(infer(None, {**b, "query_mask": qm}, cfg))
    st, conf = out["status"], out["confidence"]
    assert st.dtype == np.int32 and st.tolist() == [OK, EMPTY_MASK]
    assert status_names(st) == ["ok", "empty_mask"]
    np.testing.assert_array_equal(out["valid"], st == OK)
    assert 0.2 < conf[0] <= 1.0 and conf[1] == 0.0
    # mirrored depth on the query: the matches are the same, their 3-D points are not rigid
    mir = {**b, "query_depth": b["query_depth"][:, :, ::-1].copy()}
    out = jax.device_get(infer(None, mir, cfg))
    assert not out["valid"].any()
    assert set(status_names(out["status"])) <= {"no_consensus", "degenerate_inliers",
                                                "rejected_by_verification",
                                                "no_depth_at_matches"}


@pytest.mark.parametrize("key, msg", [
    (7, r"batch\['key'\]: got int 7, expected one PRNG key"),
    (np.array([0, 7], np.int32), r"batch\['key'\]: got an array of shape \(2,\) and dtype int32"),
    ("seed", r"batch\['key'\]: got str 'seed'"),
    (np.stack([jax.random.PRNGKey(0)] * 2), r"batch\['key'\]: got a batch of raw keys "
                                            r"\(uint32 \[2, 2\]\)"),
    (jax.random.split(jax.random.key(0), 2), r"batch\['key'\]: got a typed key array of shape "
                                             r"\(2,\)"),
])
def test_key_is_validated_with_a_clear_error(pairs, key, msg):
    b = {**_batch(pairs), "key": key}
    cfg = PipelineConfig(depth="oracle", matcher="sift", crop_size=64)
    with pytest.raises(ValueError, match=msg) as e:
        pl.validate_batch(b, cfg)
    assert "jax.random.key(seed)" in str(e.value) and "PRNGKey(seed)" in str(e.value)
    with pytest.raises(ValueError, match=msg):          # infer says the same before any jit
        infer(None, b, cfg)


def test_typed_and_raw_keys_are_accepted(pairs, oracle):
    cfg, (b, raw) = ORACLE, oracle        # raw: the batch's key, PRNGKey(0)
    for key in (jax.random.key(0), np.asarray(jax.random.PRNGKey(0)), None):
        assert pl.validate_batch({**b, "key": key}, cfg)["key"] is key
    # a typed key runs the whole pipeline to a valid pose, with the program of the raw key
    # of the same bits (the fixture compiled it) and the same result
    n = pl._pose_jit._cache_size()
    out = jax.device_get(infer(None, {**b, "key": jax.random.key(0)}, cfg))
    assert pl._pose_jit._cache_size() == n
    for k in ("T_query", "status", "confidence"):
        np.testing.assert_array_equal(out[k], raw[k], err_msg=k)
    assert out["valid"].all()
    gt = np.stack([p.query.T_m2c for p in pairs])
    assert np.all(angle_deg(out["T_query"], gt) < 3.0)


def _one_pixel(mask):
    """A mask with only the first pixel of ``mask`` set."""
    out = np.zeros_like(mask)
    v, u = np.argwhere(mask)[0]
    out[v, u] = True
    return out


def test_tiny_masks_are_mask_too_small(learned, learned_run, oracle):
    """A one-pixel query mask (pair 0) and one-pixel masks on both sides (pair 1) carry no
    pose: ``valid=False``, status ``mask_too_small``, finite placeholder poses, on the SIFT
    path and the learned one; the threshold is the config's (in pixels)."""
    from singref6d_jax.status import status_names

    b = oracle[0]
    qm, rm = b["query_mask"].copy(), b["ref_mask"].copy()
    qm[0], qm[1], rm[1] = _one_pixel(qm[0]), _one_pixel(qm[1]), _one_pixel(rm[1])
    out = jax.device_get(infer(None, {**b, "query_mask": qm, "ref_mask": rm}, ORACLE))
    assert status_names(out["status"]) == ["mask_too_small"] * 2
    assert not out["valid"].any() and np.all(out["confidence"] == 0)
    np.testing.assert_array_equal(out["T_query"], b["T_ref"])
    params, lcfg = learned
    lb = learned_run[0]
    lq = lb["query_mask"].copy()
    lq[0] = _one_pixel(lq[0])
    out = jax.device_get(infer(params, {**lb, "query_mask": lq}, lcfg))
    assert status_names(out["status"])[0] == "mask_too_small" and not out["valid"][0]
    assert np.all(np.isfinite(out["T_query"]))
    # the threshold is the config's, a value of the compiled pose program: the masks of these
    # pairs pass the default, a threshold above their pixel count does not
    n = int(b["query_mask"].sum((1, 2)).min())
    assert n >= ORACLE.min_mask_pixels and oracle[1]["valid"].all()
    n_pose = pl._pose_jit._cache_size()
    out = jax.device_get(infer(None, b, ORACLE.replace(min_mask_pixels=n + 1)))
    assert "mask_too_small" in status_names(out["status"])
    assert pl._pose_jit._cache_size() == n_pose
    with pytest.raises(ValueError, match="min_mask_pixels"):
        PipelineConfig(depth="oracle", matcher="sift", min_mask_pixels=0)


def test_relative_scale_error_is_estimated_with_the_pose(pairs, oracle):
    """A query depth 6 % too far (a monocular scale error): with the depth error modelled
    the pose comes back within 1 degree and the estimated relative scale within 1 % of
    1 / 1.06; the exact pair gives a scale of 1 within 1 %; one pose program for both (and a
    second call compiles nothing); never NaN. Exact depth by default models no error."""
    b, base = oracle
    assert ORACLE.depth_error == 0.0 and np.all(base["scale_q2r"] == 1.0)
    cfg = ORACLE.replace(depth_error=0.03)
    gt = np.stack([p.query.T_m2c for p in pairs])
    n = pl._pose_jit._cache_size()
    far = {**b, "query_depth": b["query_depth"] * np.float32(1.06)}
    out = jax.device_get(infer(None, far, cfg))
    assert pl._pose_jit._cache_size() == n + 1
    ex = jax.device_get(infer(None, b, cfg))
    assert pl._pose_jit._cache_size() == n + 1
    assert out["valid"].all() and ex["valid"].all()
    assert np.all(np.isfinite(out["T_query"])) and np.all(np.isfinite(out["scale_q2r"]))
    assert np.all(angle_deg(out["T_query"], gt) < 1.0)
    np.testing.assert_allclose(out["scale_q2r"], 1 / 1.06, rtol=0.01)
    np.testing.assert_allclose(ex["scale_q2r"], 1.0, rtol=0.01)
    # the reference's metric anchors the query: the translation is the true one (the rigid
    # stage alone would put the query ~6 % of its distance off along the rays)
    te = np.linalg.norm(out["T_query"][:, :3, 3] - gt[:, :3, 3], axis=-1)
    dist = np.linalg.norm(gt[:, :3, 3], axis=-1)
    assert np.all(te < 0.01 * dist)
    rigid = jax.device_get(infer(None, far, ORACLE))
    te_rigid = np.linalg.norm(rigid["T_query"][:, :3, 3] - gt[:, :3, 3], axis=-1)
    assert np.all(te_rigid > 2 * te)
