"""LoFTR (Flax) against kornia.feature.LoFTR on seeded random weights, through our converter.

Tolerances. Backbone features, coarse and fine transformer outputs: max|d|/max|ref| <= 1e-5
(fine windows 2e-5) against kornia in float32 -- the issue's criterion. The coarse
confidence matrix and the fine keypoints are ill-conditioned in float32 (logits of
~100-200 after the 0.1 temperature; sharp fine heatmaps): on these models kornia's own
float32 result (one torch thread) differs from kornia in float64 by 0.8-1.9e-5 (confidence)
and 0.3-2.3e-3 px (keypoints), so the issue's "1e-5 and 1e-3 px against kornia" cannot be
met by ANY float32 implementation, kornia included. Where a float64 kornia run is
affordable (reduced-width models) we therefore require our error against kornia-float64 to
be at most 1.5x kornia-float32's own error (measured: 1.01-1.22x for the confidence,
0.37-1.06x for the keypoints, i.e. we are about as accurate as the reference); for the
full-size model we require the same coarse match set and differences at that noise level
(3e-5, 5e-3 px).
"""

from __future__ import annotations

import copy
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from kornia.feature.loftr.utils.position_encoding import PositionEncodingSine

from singref6d_jax.convert.loftr import convert_checkpoint, main as convert_main
from singref6d_jax.matching.padded import Matches
from singref6d_jax.models.loftr import LoFTRConfig, apply, init, load, match
from singref6d_jax.models.loftr import loftr as loftr_module
from singref6d_jax.models.loftr.depth_fusion import (normalize_depth_features,
                                                     normalize_depth_input)
from singref6d_jax.models.loftr.position_encoding import (frequency_exponent, sine_position_encoding,
                                                          sine_position_encoding_jnp)

from testing.configs import SMALL_LOFTR, TINY_LOFTR
from testing.references import kornia_loftr, kornia_loftr_config

jax.config.update("jax_default_matmul_precision", "highest")


# ----------------------------------------------------------------------------- helpers

def kornia_cfg(small: bool, tbf: bool, thr: float = 0.0) -> dict:
    return kornia_loftr_config(small=small, temp_bug_fix=tbf, thr=thr)


def kornia_run(model, x0, x1, **extra):
    """Full kornia forward; returns (outputs, intermediates)."""
    st = {}
    hooks = [
        model.backbone.register_forward_hook(lambda mod, a, o: st.update(bb=[t.clone() for t in o])),
        model.loftr_coarse.register_forward_hook(lambda mod, a, o: st.update(tr=[t.clone() for t in o])),
        model.coarse_matching.register_forward_hook(lambda mod, a, o: st.update(data=dict(a[2]))),
        model.loftr_fine.register_forward_hook(lambda mod, a, o: st.update(fine=[t.clone() for t in o])),
    ]
    try:
        with torch.no_grad():
            out = model({"image0": x0, "image1": x1, **extra})
    finally:
        for h in hooks:
            h.remove()
    return out, st


def convert_via_file(model, tmp_path, name: str, cfg: LoFTRConfig | None = None, lightning=True):
    """state dict -> file (official Lightning layout by default) -> our converter -> load."""
    sd = model.state_dict()
    obj = {"state_dict": {f"matcher.{k}": v for k, v in sd.items()}, "epoch": 3} if lightning else sd
    src = tmp_path / name
    torch.save(obj, src)
    out = tmp_path / (name + ".npz")
    if cfg is None:
        assert convert_main(["--src", str(src), "--out", str(out)]) == 0
    else:
        convert_checkpoint(src, out, cfg=cfg)
    return load(out)


def images(B, H, W, seed):
    g = torch.Generator().manual_seed(seed)
    x0 = torch.rand(B, 1, H, W, generator=g)
    # noisy copies (shifted by one/two coarse cells for odd batch entries), so that random
    # weights still find enough mutual matches
    x1 = 0.85 * x0 + 0.15 * torch.rand(B, 1, H, W, generator=g)
    x1[1::2] = torch.roll(x1[1::2], (8, 16), (2, 3))
    return x0, x1


def rel(a, b) -> float:
    a = np.asarray(a, np.float64)
    b = np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / np.abs(b).max())


def nhwc(t):
    return t.permute(0, 2, 3, 1).numpy()


def ours_matches(res: Matches):
    """{(b, u0, v0): (kpt1, score)} of the valid slots; also checks the slot layout."""
    v = np.asarray(res.valid)
    k0, k1, sc = np.asarray(res.kpts0), np.asarray(res.kpts1), np.asarray(res.score)
    out = {}
    for b in range(v.shape[0]):
        n = int(v[b].sum())
        assert v[b, :n].all() and not v[b, n:].any(), "valid slots must come first"
        assert np.all(np.diff(sc[b, :n]) <= 0), "valid slots must be sorted by score"
        assert np.all(k0[b, n:] == 0) and np.all(sc[b, n:] == 0)
        for s in range(n):
            out[(b, float(k0[b, s, 0]), float(k0[b, s, 1]))] = (k1[b, s], sc[b, s])
    return out


def kornia_matches(out):
    return {(int(b), float(p0[0]), float(p0[1])): (p1, c) for b, p0, p1, c in zip(
        out["batch_indexes"].numpy(), out["keypoints0"].numpy().astype(np.float64),
        out["keypoints1"].numpy().astype(np.float64), out["confidence"].numpy())}


def check_dense_parity(diag, st, B, tol=1e-5):
    """Backbone features and coarse transformer outputs vs kornia (float32): <= tol."""
    bc, bf = st["bb"]
    errs = {
        "backbone_coarse": rel(np.concatenate([diag["feat_c0"], diag["feat_c1"]]), nhwc(bc)),
        "backbone_fine": rel(np.concatenate([diag["feat_f0"], diag["feat_f1"]]), nhwc(bf)),
        "transformer0": rel(diag["coarse0"], st["tr"][0].numpy()),
        "transformer1": rel(diag["coarse1"], st["tr"][1].numpy()),
    }
    assert np.asarray(diag["feat_c0"]).shape[0] == B
    for k, e in errs.items():
        assert e <= tol, f"{k}: max|d|/max|ref| = {e:.3g} > {tol}"
    return errs


def check_fine_features(diag, st, tol=1e-5):
    """Transformed fine windows of every kornia match vs ours, matched by (b, i)."""
    d = st["data"]
    slot = {}
    ii, v = np.asarray(diag["i_ids"]), np.asarray(diag["coarse_valid"])
    for b in range(ii.shape[0]):
        for s in range(ii.shape[1]):
            if v[b, s]:
                slot[(b, int(ii[b, s]))] = s
    f0, f1 = np.asarray(diag["fine0"]), np.asarray(diag["fine1"])
    idx = [slot[(int(b), int(i))] for b, i in zip(d["b_ids"], d["i_ids"])]
    bs = d["b_ids"].numpy()
    e0 = rel(f0[bs, idx], st["fine"][0].numpy())
    e1 = rel(f1[bs, idx], st["fine"][1].numpy())
    assert e0 <= tol and e1 <= tol, f"fine transformer: {e0:.3g}, {e1:.3g} > {tol}"


def check_match_sets(res, diag, st, out):
    d = st["data"]
    kset = set(zip(d["b_ids"].tolist(), d["i_ids"].tolist(), d["j_ids"].tolist()))
    ii, jj, v = (np.asarray(diag[k]) for k in ("i_ids", "j_ids", "coarse_valid"))
    oset = {(b, int(ii[b, s]), int(jj[b, s])) for b in range(ii.shape[0])
            for s in range(ii.shape[1]) if v[b, s]}
    assert len(kset) >= 10, f"test needs coarse matches, kornia found {len(kset)}"
    assert oset == kset, f"coarse match sets differ: {len(oset ^ kset)} of {len(kset)}"
    om, km = ours_matches(res), kornia_matches(out)
    assert set(om) == set(km)
    return om, km


def kpt_err(a, b):
    return max(float(np.abs(np.asarray(a[k][0], np.float64) - b[k][0]).max()) for k in b)


# ----------------------------------------------------------------------------- parity

def test_position_encoding_matches_kornia_both_variants():
    traced_pe = jax.jit(lambda e: sine_position_encoding_jnp(256, 30, 40, e))   # one compile
    for tbf in (False, True):
        ref = PositionEncodingSine(256, max_shape=(30, 40), temp_bug_fix=tbf).pe[0].permute(1, 2, 0).numpy()
        ours = sine_position_encoding(256, 30, 40, tbf)
        assert np.abs(ours - ref).max() <= 1e-5
        # the traced variant the model uses (exponent as a run-time value)
        traced = traced_pe(jnp.float32(frequency_exponent(256, tbf)))
        assert np.abs(np.asarray(traced) - ref).max() <= 1e-5
    # the two variants really differ (the flag matters)
    assert np.abs(sine_position_encoding(256, 30, 40, True) - sine_position_encoding(256, 30, 40, False)).max() > 0.1


def test_winograd_conv_matches_direct_and_float64():
    """F(2x2, 3x3) Winograd == direct 3x3 convolution, odd sizes included, and at least as
    close to float64 as XLA's direct convolution."""
    from singref6d_jax.models.loftr.backbone import conv3x3_winograd
    rng = np.random.default_rng(0)
    for n, h, w, c, o in [(2, 16, 24, 40, 24), (1, 13, 7, 8, 5)]:
        x = rng.standard_normal((n, h, w, c)).astype(np.float32)
        k = (0.1 * rng.standard_normal((3, 3, c, o))).astype(np.float32)
        ref = torch.nn.functional.conv2d(torch.from_numpy(x.transpose(0, 3, 1, 2)).double(),
                                         torch.from_numpy(k.transpose(3, 2, 0, 1)).double(),
                                         padding=1).numpy().transpose(0, 2, 3, 1)
        wino = np.asarray(jax.jit(conv3x3_winograd)(jnp.asarray(x), jnp.asarray(k)))
        direct = np.asarray(jax.lax.conv_general_dilated(
            jnp.asarray(x), jnp.asarray(k), (1, 1), ((1, 1), (1, 1)),
            dimension_numbers=("NHWC", "HWIO", "NHWC")))
        assert wino.shape == ref.shape
        assert rel(wino, ref) <= max(2 * rel(direct, ref), 1e-6)


def test_parity_full_160x224_outdoor_via_cli(tmp_path):
    """Official architecture, non-square 160x224 (a 20x28 coarse grid), batch 2,
    temp_bug_fix=False inferred from the file name (outdoor_ds.ckpt, Lightning layout),
    default fine buckets."""
    kc = kornia_cfg(small=False, tbf=False)
    km = kornia_loftr(kc, seed=0)
    params, cfg = convert_via_file(km, tmp_path, "outdoor_ds.ckpt")
    assert cfg.temp_bug_fix is False
    cfg = dataclasses.replace(cfg, threshold=0.0, depth_fusion="none")
    x0, x1 = images(2, 160, 224, seed=2)
    out, st = kornia_run(km, x0, x1)
    res, diag = match(params, cfg, jnp.asarray(x0.numpy()[:, 0]), jnp.asarray(x1.numpy()[:, 0]),
                      diagnostics=True)
    check_dense_parity(diag, st, 2)
    # float32 noise level (see module docstring): on this model kornia-f32 differs from
    # kornia-f64 by 9.0e-6 (confidence) and 2.3e-3 px (keypoints); ours by 4.4e-6 / 0.8e-3 px
    assert rel(diag["conf_matrix"], st["data"]["conf_matrix"].numpy()) <= 3e-5
    om, km_ = check_match_sets(res, diag, st, out)
    check_fine_features(diag, st, tol=2e-5)
    assert kpt_err(om, km_) <= 5e-3
    sc_o = np.array([om[k][1] for k in km_]); sc_k = np.array([km_[k][1] for k in km_])
    conf_max = float(st["data"]["conf_matrix"].abs().max())
    assert np.abs(sc_o - sc_k).max() <= 3e-5 * conf_max


SMALL_ARCH = SMALL_LOFTR


@pytest.fixture(scope="module")
def small_kornia_converted(tmp_path_factory):
    """One reduced-width kornia model, converted once through our file converter."""
    kc = kornia_cfg(small=True, tbf=False)
    km = kornia_loftr(kc, seed=11)
    params, cfg = convert_via_file(km, tmp_path_factory.mktemp("small"), "loftr_outdoor.ckpt",
                                   cfg=SMALL_ARCH)
    assert cfg.temp_bug_fix is False      # inferred from the name
    return km, params, cfg


@pytest.mark.parametrize("H,W", [(128, 128), (160, 224)])
def test_parity_small_both_pe_variants_against_float64(small_kornia_converted, H, W):
    """Reduced-width model, batch 2, both temp_bug_fix settings (one compiled program: the
    flag is a run-time value). Dense tensors <= 1e-5 vs kornia-f32; the confidence matrix and
    the fine keypoints at least as accurate as kornia's own float32 (both vs kornia-f64)."""
    km, params, cfg0 = small_kornia_converted
    x0, x1 = images(2, H, W, seed=3)
    i0, i1 = jnp.asarray(x0.numpy()[:, 0]), jnp.asarray(x1.numpy()[:, 0])
    for tbf in (False, True):
        km.pos_encoding = PositionEncodingSine(SMALL_LOFTR.d_coarse, temp_bug_fix=tbf)
        km64 = copy.deepcopy(km).double()
        cfg = dataclasses.replace(cfg0, threshold=0.0, depth_fusion="none", fine_buckets=(),
                                  temp_bug_fix=tbf)
        out32, st32 = kornia_run(km, x0, x1)
        out64, st64 = kornia_run(km64, x0.double(), x1.double())
        res, diag = match(params, cfg, i0, i1, diagnostics=True)
        check_dense_parity(diag, st32, 2)
        om, km32 = check_match_sets(res, diag, st32, out32)
        km64_ = kornia_matches(out64)
        assert set(km64_) == set(km32)
        check_fine_features(diag, st32, tol=2e-5)
        c64 = st64["data"]["conf_matrix"].numpy()
        e_ours = rel(diag["conf_matrix"], c64)
        e_ref = rel(st32["data"]["conf_matrix"].numpy(), c64)
        assert e_ours <= 1.5 * e_ref + 1e-6, f"confidence: ours {e_ours:.3g} vs kornia-f32 {e_ref:.3g}"
        k_ours, k_ref = kpt_err(om, km64_), kpt_err(km32, km64_)
        assert k_ours <= 1.5 * k_ref + 1e-4, f"keypoints: ours {k_ours:.3g} px vs kornia-f32 {k_ref:.3g}"
        sc_o = np.array([om[k][1] for k in km32]); sc_k = np.array([km32[k][1] for k in km32])
        assert np.abs(sc_o - sc_k).max() <= 3e-5 * float(np.abs(c64).max())


def test_parity_small_masked_attention_and_confidence(small_kornia_converted):
    """With object masks the attention and the confidence matrix equal kornia's (kornia also
    samples a mask at the pixel each coarse cell sits on); masked pairs have confidence 0."""
    km, params, cfg = small_kornia_converted
    km.pos_encoding = PositionEncodingSine(SMALL_LOFTR.d_coarse, temp_bug_fix=True)
    cfg = dataclasses.replace(cfg, threshold=0.0, depth_fusion="none", fine_buckets=(),
                              temp_bug_fix=True)
    H, W = 240, 320
    x0, x1 = images(2, H, W, seed=4)
    yy, xx = np.mgrid[:H, :W]
    m0 = np.broadcast_to(((yy - 120) ** 2 + (xx - 150) ** 2 < 95 ** 2), (2, H, W)).copy()
    m1 = np.zeros((2, H, W), bool)
    m1[:, 30:220, 40:260] = True
    m1[1, :, :120] = False
    out, st = kornia_run(km, x0, x1, mask0=torch.from_numpy(m0), mask1=torch.from_numpy(m1))
    res, diag = match(params, cfg, jnp.asarray(x0.numpy()[:, 0]), jnp.asarray(x1.numpy()[:, 0]),
                      jnp.asarray(m0), jnp.asarray(m1), diagnostics=True)
    assert rel(diag["coarse0"], st["tr"][0].numpy()) <= 1e-5
    assert rel(diag["coarse1"], st["tr"][1].numpy()) <= 1e-5
    assert rel(diag["conf_matrix"], st["data"]["conf_matrix"].numpy()) <= 1e-4
    cell = (m0[:, ::8, ::8].reshape(2, -1)[:, :, None] & m1[:, ::8, ::8].reshape(2, -1)[:, None, :])
    conf = np.asarray(diag["conf_matrix"])
    assert np.all(conf[~cell] == 0) and conf[cell].max() > 0
    assert int(np.asarray(res.valid).sum()) > 0


# ----------------------------------------------------------------------------- masks, depth

# The semantic tests below use the tiny test architecture (one self/cross pair of 2 heads: the
# properties they check do not depend on the widths or depths) and direct convolutions (half
# the compile time of the Winograd default); the parity tests above cover both.
TINY_CFG = dataclasses.replace(TINY_LOFTR, threshold=0.0, num_slots=256, fine_buckets=(),
                               depth_fusion="none", winograd=False)


@pytest.fixture(scope="module")
def tiny_params():
    return init(jax.random.PRNGKey(0), TINY_CFG)


def _pair(B, H, W, seed):
    x0, x1 = images(B, H, W, seed)
    return jnp.asarray(x0.numpy()[:, 0]), jnp.asarray(x1.numpy()[:, 0])


def _lookup(mask, uv):
    col = np.round(uv[:, 0]).astype(int)
    row = np.round(uv[:, 1]).astype(int)
    inside = (col >= 0) & (col < mask.shape[1]) & (row >= 0) & (row < mask.shape[0])
    return inside & mask[np.clip(row, 0, mask.shape[0] - 1), np.clip(col, 0, mask.shape[1] - 1)]


STD = (2, 64, 96)


def test_no_match_outside_masks_and_empty_mask(tiny_params):
    B, H, W = STD
    i0, i1 = _pair(B, H, W, seed=5)
    rng = np.random.default_rng(0)
    # ragged, noisy masks: blobs with random holes, so that cells, fine offsets and pixels disagree
    yy, xx = np.mgrid[:H, :W]
    m0 = ((yy - 32) ** 2 / 28 ** 2 + (xx - 45) ** 2 / 40 ** 2 < 1) & (rng.random((B, H, W)) > 0.3)
    m1 = ((yy - 30) ** 2 / 26 ** 2 + (xx - 50) ** 2 / 42 ** 2 < 1) & (rng.random((B, H, W)) > 0.3)
    plain = match(tiny_params, TINY_CFG, i0, i1)
    masked = match(tiny_params, TINY_CFG, i0, i1, jnp.asarray(m0), jnp.asarray(m1))
    pv = np.asarray(plain.valid)
    mv = np.asarray(masked.valid)
    assert mv.sum() > 0, "the masked run must still find matches"
    outside_plain = 0
    for b in range(B):
        k0 = np.asarray(masked.kpts0)[b][mv[b]]
        k1 = np.asarray(masked.kpts1)[b][mv[b]]
        assert _lookup(m0[b], k0).all() and _lookup(m1[b], k1).all()
        p0 = np.asarray(plain.kpts0)[b][pv[b]]
        p1 = np.asarray(plain.kpts1)[b][pv[b]]
        outside_plain += int((~(_lookup(m0[b], p0) & _lookup(m1[b], p1))).sum())
    assert outside_plain > 0, "without masks some matches land outside: the test has power"
    ours_matches(masked)   # slot layout: valid first, sorted
    # the depth-aware path honours the masks too (depth statistics are taken inside them)
    yy3 = np.broadcast_to(yy, (B, H, W))
    depth = jnp.asarray((0.5 + 0.004 * yy3).astype(np.float32))
    cd = dataclasses.replace(TINY_CFG, depth_fusion="add", depth_weight=0.5)
    md = match(tiny_params, cd, i0, i1, jnp.asarray(m0), jnp.asarray(m1), depth, depth)
    dv = np.asarray(md.valid)
    assert dv.sum() > 0
    for b in range(B):
        assert _lookup(m0[b], np.asarray(md.kpts0)[b][dv[b]]).all()
        assert _lookup(m1[b], np.asarray(md.kpts1)[b][dv[b]]).all()

    empty = np.zeros((B, H, W), bool)
    e = match(tiny_params, TINY_CFG, i0, i1, jnp.asarray(empty), jnp.asarray(m1))
    assert int(np.asarray(e.valid).sum()) == 0
    assert all(np.isfinite(np.asarray(a, np.float32)).all() for a in e)
    e1 = match(tiny_params, TINY_CFG, i0, i1, jnp.asarray(m0), jnp.asarray(empty))
    assert int(np.asarray(e1.valid).sum()) == 0


def test_depth_fusion_zero_weight_equals_plain_and_positive_weight_differs(tiny_params):
    B, H, W = STD
    i0, i1 = _pair(B, H, W, seed=6)
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[:H, :W]
    d0 = (0.6 + 0.2 * np.sin(xx / 7.0) * np.cos(yy / 5.0))[None].repeat(B, 0).astype(np.float32)
    d1 = (0.9 + 0.3 * rng.random((B, H, W))).astype(np.float32)
    d0[:, :5] = 0.0  # invalid pixels
    d0, d1 = jnp.asarray(d0), jnp.asarray(d1)
    plain = match(tiny_params, TINY_CFG, i0, i1)
    assert int(np.asarray(plain.valid).sum()) > 0
    for fusion in ("add", "pe"):
        c0 = dataclasses.replace(TINY_CFG, depth_fusion=fusion, depth_weight=0.0)
        got = match(tiny_params, c0, i0, i1, depth0=d0, depth1=d1)
        for a, b in zip(got, plain):
            assert np.array_equal(np.asarray(a), np.asarray(b)), f"{fusion}, w=0 must equal plain"
    for fusion in ("add", "pe"):   # the weight is a run-time value: no recompilation
        c1 = dataclasses.replace(TINY_CFG, depth_fusion=fusion, depth_weight=0.5)
        got = match(tiny_params, c1, i0, i1, depth0=d0, depth1=d1)
        assert all(np.isfinite(np.asarray(a, np.float32)).all() for a in got)
        assert not np.array_equal(np.asarray(got.kpts1), np.asarray(plain.kpts1)), fusion


# jitted (the percentile static), as inside the model: one program per input signature
# instead of one per eager operation and shape
_normalize_depth_input = jax.jit(normalize_depth_input, static_argnums=2)
_normalize_depth_features = jax.jit(normalize_depth_features)


def test_depth_input_normalisation_properties():
    rng = np.random.default_rng(2)
    d = (0.5 + rng.random((2, 32, 40))).astype(np.float32)
    mask = np.zeros((2, 32, 40), bool)
    mask[:, 4:28, 6:30] = True
    valid = mask & (d > 0)
    a = np.asarray(_normalize_depth_input(d, valid, 1.0))
    assert a.min() >= 0 and a.max() <= 1 and np.all(a[~mask] == 0)
    # invariant to the object's distance and depth extent (affine depth changes)
    b = np.asarray(_normalize_depth_input(3.0 * d + 2.0, valid, 1.0))
    assert np.abs(a - b).max() <= 1e-5
    # near is bright: the nearest valid pixel maps to 1, the farthest to 0 (0th percentile)
    c = np.asarray(_normalize_depth_input(d, valid, 0.0))
    dm = np.where(mask, d, np.nan)
    for i in range(2):
        assert c[i][np.unravel_index(np.nanargmin(dm[i]), d.shape[1:])] == pytest.approx(1.0)
        assert c[i][np.unravel_index(np.nanargmax(dm[i]), d.shape[1:])] == pytest.approx(0.0)
    # no valid pixel, flat depth -> no NaN
    z = np.asarray(_normalize_depth_input(d, np.zeros_like(valid), 1.0))
    assert np.all(z == 0)
    f = np.asarray(_normalize_depth_input(np.full((1, 8, 8), 2.0, np.float32),
                                          np.ones((1, 8, 8), bool), 1.0))
    assert np.all(f == 1.0)


def test_depth_feature_normalisation_matches_rgb_spread():
    rng = np.random.default_rng(3)
    fd = (50.0 + 30.0 * rng.standard_normal((2, 6, 7, 5))).astype(np.float32)
    fi = (rng.standard_normal((2, 6, 7, 5)) * np.array([0.5, 1, 2, 3, 0.1])).astype(np.float32)
    valid = np.ones((2, 6, 7), bool)
    valid[1, :3] = False
    n = np.asarray(_normalize_depth_features(fd, fi, valid))
    for b in range(2):
        v = valid[b]
        assert np.abs(n[b][v].mean(0)).max() <= 1e-4
        assert np.allclose(n[b][v].std(0), fi[b][v].std(0), rtol=1e-3)
    const = np.asarray(_normalize_depth_features(np.ones((1, 4, 4, 3), np.float32),
                                                 fi[:1, :4, :4, :3]))
    assert np.all(np.isfinite(const)) and np.abs(const).max() <= 1e-6
    none = np.asarray(_normalize_depth_features(fd[:1], fi[:1], np.zeros((1, 6, 7), bool)))
    assert np.all(none == 0)


# ----------------------------------------------------------------------------- jit, input checks

def test_match_traces_once_per_shape(tiny_params):
    B, H, W = STD
    u0 = (np.asarray(_pair(B, H, W, seed=7)[0]) * 255).astype(np.uint8)   # a signature of its own
    u1 = (np.asarray(_pair(B, H, W, seed=8)[0]) * 255).astype(np.uint8)
    traces = loftr_module._forward_jit._cache_size
    before = traces()
    a = match(tiny_params, TINY_CFG, u0, u1)
    jax.block_until_ready(a)
    assert traces() - before == 1
    # new data, and new run-time scalars: no retrace
    b = match(tiny_params, TINY_CFG, u1, u0)
    c = match(tiny_params, dataclasses.replace(TINY_CFG, threshold=0.3, temperature=0.2,
                                              temp_bug_fix=True), u0, u1)
    jax.block_until_ready((b, c))
    assert traces() - before == 1
    assert a.kpts0.shape == (B, TINY_CFG.num_slots, 2) and a.valid.dtype == jnp.bool_
    assert not np.array_equal(np.asarray(a.valid), np.asarray(c.valid))   # the scalars took effect
    # a structural change (another batch size) traces again, once
    match(tiny_params, TINY_CFG, u0[:1], u1[:1])
    match(tiny_params, TINY_CFG, u1[:1], u0[:1])
    assert traces() - before == 2


def test_bad_inputs_raise(tiny_params):
    ok = jnp.zeros((2, 64, 64))
    with pytest.raises(ValueError, match="image0.*multiples of 8"):
        match(tiny_params, TINY_CFG, jnp.zeros((2, 60, 64)), ok)
    with pytest.raises(ValueError, match="image1.*multiples of 8"):
        match(tiny_params, TINY_CFG, ok, jnp.zeros((2, 64, 70)))
    with pytest.raises(ValueError, match="image0.*colour.*convert_rgb"):
        match(tiny_params, TINY_CFG, jnp.zeros((2, 64, 64, 3)), ok)
    with pytest.raises(ValueError, match="image1.*batch"):
        match(tiny_params, TINY_CFG, ok, jnp.zeros((3, 64, 64)))
    with pytest.raises(ValueError, match="mask0.*shape"):
        match(tiny_params, TINY_CFG, ok, ok, jnp.ones((2, 32, 64), bool))
    with pytest.raises(ValueError, match="image0.*dtype"):
        match(tiny_params, TINY_CFG, jnp.zeros((2, 64, 64), jnp.int32), ok)
    with pytest.raises(ValueError, match="depth0.*depth_fusion='none'"):
        match(tiny_params, TINY_CFG, ok, ok, depth0=ok, depth1=ok)
    with pytest.raises(ValueError, match="depth1.*None"):
        match(tiny_params, dataclasses.replace(TINY_CFG, depth_fusion="add"), ok, ok, depth0=ok)
    with pytest.raises(ValueError, match="image0.*shape"):
        apply(tiny_params, TINY_CFG, jnp.zeros((64, 64)), ok)
    with pytest.raises(ValueError, match="depth_fusion"):
        LoFTRConfig(depth_fusion="concat")
    with pytest.raises(ValueError, match="initial_dim"):
        LoFTRConfig(initial_dim=64)


def test_rgb_conversion_flag(tiny_params):
    B, H, W = STD
    rgb = (np.random.default_rng(4).random((B, H, W, 3)) * 255).astype(np.uint8)
    gray = (rgb / 255.0).astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)
    a = match(tiny_params, TINY_CFG, rgb, rgb, convert_rgb=True)
    b = match(tiny_params, TINY_CFG, jnp.asarray(gray), jnp.asarray(gray))
    assert int(np.asarray(b.valid).sum()) > 0
    assert np.array_equal(np.asarray(a.valid), np.asarray(b.valid))
    np.testing.assert_allclose(np.asarray(a.kpts1), np.asarray(b.kpts1), atol=1e-3)
