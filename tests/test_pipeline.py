"""infer / encode_reference: the whole pipeline on small random models and synthetic pairs."""
import jax
import numpy as np
import pytest

from singref6d_jax import pipeline as pl
from singref6d_jax.data.synthetic import make_pair
from singref6d_jax.geometry import rotation_error, translation_error
from singref6d_jax.models import depth_anything as dav2
from singref6d_jax.models import singref_depth as sd
from singref6d_jax.models.loftr import loftr
from singref6d_jax.pipeline import PipelineConfig, encode_reference, infer

TINY_DAV2 = dav2.get_config("vits", metric=True, max_depth=10.0, depth=4, layer_idx=(0, 1, 2, 3),
                            embed_dim=48, num_heads=2, features=16, out_channels=(8, 16, 32, 48),
                            input_size=56)
TINY_LOFTR = loftr.LoFTRConfig(initial_dim=16, block_dims=(16, 24, 32), coarse_nhead=2,
                               coarse_layers=("self", "cross"), fine_nhead=2, num_slots=64,
                               threshold=0.0)
HW = (96, 128)


def _batch(pairs, depth=True):
    b = {"query_rgb": np.stack([p.query.rgb for p in pairs]),
         "ref_rgb": np.stack([p.ref.rgb for p in pairs]),
         "query_mask": np.stack([p.query.mask for p in pairs]),
         "ref_mask": np.stack([p.ref.mask for p in pairs]),
         "K_query": np.stack([p.query.K for p in pairs]),
         "K_ref": np.stack([p.ref.K for p in pairs]),
         "T_ref": np.stack([p.ref.T_m2c for p in pairs]), "key": jax.random.PRNGKey(0)}
    if depth:
        b["query_depth"] = np.stack([p.query.depth for p in pairs])
        b["ref_depth"] = np.stack([p.ref.depth for p in pairs])
    return b


@pytest.fixture(scope="module")
def pairs():
    return [make_pair("box", angle_deg=25, hw=HW, distance=0.25, seed=s) for s in (0, 1)]


@pytest.fixture(scope="module")
def learned():
    mcfg = sd.SingRefDepthConfig(depth=TINY_DAV2)
    p = sd.init(jax.random.PRNGKey(0), mcfg)
    params = {"depth": p["depth"], "scaler": p["scaler"],
              "matcher": loftr.init(jax.random.PRNGKey(1), TINY_LOFTR)}
    cfg = PipelineConfig(depth="learned", matcher="loftr", depth_model=mcfg, loftr=TINY_LOFTR,
                         crop_size=64)
    return params, cfg


def test_oracle_sift_recovers_pose(pairs):
    out = infer(None, _batch(pairs), PipelineConfig(depth="oracle", matcher="sift", crop_size=128))
    assert out["T_query"].shape == (2, 4, 4) and out["valid"].all()
    gt = np.stack([p.query.T_m2c for p in pairs])
    assert np.all(np.rad2deg(np.asarray(rotation_error(out["T_query"], gt))) < 3.0)
    assert np.all(np.asarray(translation_error(out["T_query"], gt)) < 0.01)
    # matches are reported in full-image pixels and lie in the masks
    m = out["matches"]
    for b in range(2):
        k0 = np.round(np.asarray(m.kpts0[b])[np.asarray(m.valid[b])]).astype(int)
        assert pairs[b].query.mask[k0[:, 1], k0[:, 0]].mean() > 0.95


def test_learned_loftr_one_jit_shapes_and_never_nan(pairs, learned):
    params, cfg = learned
    b = _batch(pairs, depth=False)
    n0 = pl.TRACE_COUNT["core"]
    out = infer(params, b, cfg)
    out2 = infer(params, {**b, "key": jax.random.PRNGKey(0)}, cfg)
    assert pl.TRACE_COUNT["core"] == n0 + 1               # one trace per shape
    assert out["depth_query"].shape == (2, 64, 64) and out["matches"].kpts0.shape == (2, 64, 2)
    assert np.all(np.isfinite(np.asarray(out["T_query"])))
    assert np.all(np.asarray(out["depth_query"]) > 0)
    np.testing.assert_array_equal(np.asarray(out["T_query"]), np.asarray(out2["T_query"]))
    v = np.asarray(out["matches"].valid)
    assert v.any()                                       # threshold 0: random weights match
    for i in range(2):                                   # every match inside both masks
        k0 = np.round(np.asarray(out["matches"].kpts0[i])[v[i]]).astype(int)
        k1 = np.round(np.asarray(out["matches"].kpts1[i])[v[i]]).astype(int)
        assert pairs[i].query.mask[k0[:, 1], k0[:, 0]].all()
        assert pairs[i].ref.mask[k1[:, 1], k1[:, 0]].all()


def test_reference_cache_equals_uncached(pairs, learned):
    params, cfg = learned
    b = _batch(pairs, depth=False)
    full = infer(params, b, cfg)
    q = {k: v for k, v in b.items() if not k.startswith("ref_") and k != "K_ref"}
    refs = {k: b[k] for k in ("ref_rgb", "ref_mask", "K_ref")}
    cached = infer(params, q, cfg, ref_cache=encode_reference(params, refs, cfg))
    keys = ("T_query", "T_q2r", "valid", "num_inliers", "inliers", "depth_query", "depth_ref")
    for k in keys:                                        # exactly equal
        np.testing.assert_array_equal(np.asarray(cached[k]), np.asarray(full[k]), err_msg=k)
    for a, c in zip(full["matches"], cached["matches"]):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(c))
    # one reference (batch 1) serving both queries: the same reference as pair 0's
    same = _batch([pairs[0], pairs[0]], depth=False)
    one = encode_reference(params, {k: same[k][:1] for k in ("ref_rgb", "ref_mask", "K_ref")}, cfg)
    qs = {k: v for k, v in same.items() if not k.startswith("ref_") and k != "K_ref"}
    served = infer(params, qs, cfg, ref_cache=one)
    np.testing.assert_allclose(np.asarray(served["depth_ref"][1]), np.asarray(full["depth_ref"][0]),
                               rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(served["depth_ref"][0]), np.asarray(served["depth_ref"][1]))
    two = encode_reference(params, refs, cfg)                      # batch 2 cannot serve 3
    q3 = {k: (np.concatenate([v, v[:1]]) if k != "key" else v) for k, v in qs.items()}
    with pytest.raises(ValueError, match="ref_cache: got batch 2, expected 1 or 3"):
        infer(params, q3, cfg, ref_cache=two)


def test_bad_input_and_invalid_pairs(pairs, learned):
    cfg = PipelineConfig(depth="oracle", matcher="sift", crop_size=64)
    b = _batch(pairs)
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
    out = infer(None, {**b, "query_mask": qm, "query_depth": qd}, cfg)
    assert not np.asarray(out["valid"]).any()
    assert np.all(np.isfinite(np.asarray(out["T_query"])))
    np.testing.assert_array_equal(np.asarray(out["T_query"]), b["T_ref"])
    params, lcfg = learned
    out = infer(params, {**_batch(pairs, depth=False), "query_mask": qm}, lcfg)
    assert not bool(out["valid"][0]) and np.all(np.isfinite(np.asarray(out["T_query"])))
