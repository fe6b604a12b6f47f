"""Token scalers, dynamic scale layer, SingRef depth wrapper and the optional depth prior."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from singref6d_jax import losses
from singref6d_jax.checkpoint import flatten_tree, unflatten_tree
from singref6d_jax.models import depth_anything as dav2
from singref6d_jax.models import singref_depth as sr
from singref6d_jax.models import token_scaler as ts
from singref6d_jax.models.resample import resize_bilinear_align_corners
from testing.configs import TINY_DAV2, TINY_SCALER

jax.config.update("jax_default_matmul_precision", "highest")

# The suite's tiny DAv2 (4 blocks, width 48, head width 16) and narrow scalers.
CFG = sr.SingRefDepthConfig(depth=TINY_DAV2, scaler=TINY_SCALER)
X_SHAPE = (2, 42, 56, 3)  # batch 2, non-square, patch grid 3 x 4


def _random_tree(shapes, seed):
    """Seeded random weights for a param-shape tree (fan-in scaled normals)."""
    rng = np.random.default_rng(seed)

    def draw(s):
        shape = tuple(s.shape)
        std = 1.0 / np.sqrt(np.prod(shape[:-1])) if len(shape) >= 2 else 0.1
        return jnp.asarray(rng.normal(0.0, std, shape).astype(np.float32))

    return jax.tree_util.tree_map(draw, shapes)


@pytest.fixture(scope="module")
def model():
    shapes = unflatten_tree({k: jax.ShapeDtypeStruct(s, jnp.float32)
                             for k, s in dav2.param_shapes(TINY_DAV2).items()})
    depth_params = _random_tree(shapes, 0)
    params = sr.init(jax.random.PRNGKey(1), CFG, depth_params=depth_params)
    x = jnp.asarray(np.random.default_rng(2).normal(size=X_SHAPE).astype(np.float32))
    apply_sr = lambda p, x: sr.apply_jit(p, CFG, x, return_aux=True)  # noqa: E731
    apply_dav2 = jax.jit(lambda p, x: dav2.apply(p, TINY_DAV2, x))
    return {"params": params, "x": x, "apply_sr": apply_sr, "apply_dav2": apply_dav2}


def _perturb(tree, seed, scale=0.05, pred=lambda path: True):
    """Seeded noise added to the leaves ``pred`` selects (float32; added in NumPy: an eager JAX
    add would compile a program per leaf shape)."""
    rng = np.random.default_rng(seed)
    flat = flatten_tree(tree)
    out = {k: (jnp.asarray(np.asarray(v) + scale * rng.normal(size=v.shape).astype(np.float32))
               if pred(k) else v) for k, v in flat.items()}
    return unflatten_tree(out)


def _zeros(shapes):
    """Zero leaves for a param-shape tree (NumPy: ``jnp.zeros`` compiles per shape)."""
    return jax.tree_util.tree_map(lambda s: np.zeros(s.shape, np.float32), shapes)


# ------------------------------------------------------------------ whole model


def test_zero_init_is_bit_identical_to_vanilla_dav2(model):
    p, x = model["params"], model["x"]
    y, aux = model["apply_sr"](p, x)
    y0 = model["apply_dav2"](p["depth"], x)
    assert y.shape == (2, 42, 56)
    np.testing.assert_array_equal(np.asarray(y), np.asarray(y0))
    np.testing.assert_array_equal(np.asarray(aux["s_a"]), np.ones(2, np.float32))
    assert sorted(aux["scaler_in"]) == [1, 2, 3, 4]
    for lvl in (1, 2, 3, 4):
        np.testing.assert_array_equal(np.asarray(aux["scaler_out"][lvl]),
                                      np.asarray(aux["scaler_in"][lvl]))
    # resolutions each scaler sees: F_4 (2x2), F'_4 (3x4), F'_3 (6x8), F'_2 (12x16)
    assert {l: aux["scaler_in"][l].shape[1:3] for l in (1, 2, 3, 4)} == \
        {4: (2, 2), 3: (3, 4), 2: (6, 8), 1: (12, 16)}
    before = sr.apply_jit._cache_size()
    diag = sr.scaler_diagnostics(p, CFG, x)
    for lvl in (1, 2, 3, 4):
        assert float(diag[lvl]["mean_abs_ratio"]) == 1.0
        assert float(diag[lvl]["gain"]) == pytest.approx(1.0, abs=1e-6)
        assert float(diag[lvl]["rel_change"]) == 0.0
    np.testing.assert_array_equal(np.asarray(diag["s_a"]), [1.0, 1.0])
    # negative control: a non-zero residual conv changes the output, so the check can fail
    for lvl in (1, 4):
        pert = {"depth": p["depth"], "scaler": _perturb(
            p["scaler"], 3, pred=lambda k, l=lvl: k.startswith(f"level_{l}/zero_conv"))}
        y1, _ = model["apply_sr"](pert, x)
        assert not np.array_equal(np.asarray(y1), np.asarray(y0)), lvl
        assert float(sr.scaler_diagnostics(pert, CFG, x)[lvl]["rel_change"]) > 0.0
    assert sr.apply_jit._cache_size() == before  # one trace per shape (fixture's first call)


def test_train_step_updates_only_scaler_params(model):
    p, x = model["params"], model["x"]
    rng = np.random.default_rng(4)
    B, H, W = X_SHAPE[:3]
    gt = jnp.asarray(rng.uniform(0.5, 3.0, (B, H, W)).astype(np.float32))
    valid = jnp.asarray(rng.uniform(size=(B, H, W)) > 0.1)
    obj = np.zeros((B, H, W), bool)
    obj[:, 10:30, 15:40] = True
    obj = jnp.asarray(obj)
    img = jnp.asarray(rng.uniform(size=(B, H, W, 3)).astype(np.float32))
    K = jnp.asarray([[40.0, 0, 28], [0, 40.0, 21], [0, 0, 1]], jnp.float32)
    tx = optax.multi_transform({"trainable": optax.adamw(1e-2, weight_decay=1e-3),
                                "frozen": optax.set_to_zero()}, sr.param_labels(p))
    traces = []

    def loss_fn(params):
        pred = sr.apply(params, CFG, x)
        return losses.total_depth_loss(pred, gt, valid, obj, img, K)[0]

    @jax.jit
    def step(params, opt_state):
        traces.append(1)
        loss, grads = jax.value_and_grad(loss_fn)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss, grads

    opt_state = tx.init(p)
    p1, opt_state, loss0, g0 = step(p, opt_state)
    p2, opt_state, loss1, g1 = step(p1, opt_state)
    assert len(traces) == 1
    assert np.isfinite(float(loss0)) and np.isfinite(float(loss1))
    # frozen DAv2: zero gradients and bit-unchanged weights
    for leaf in jax.tree_util.tree_leaves(g0["depth"]) + jax.tree_util.tree_leaves(g1["depth"]):
        assert not np.any(np.asarray(leaf))
    for a, b in zip(jax.tree_util.tree_leaves(p["depth"]), jax.tree_util.tree_leaves(p2["depth"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    gs0 = flatten_tree(g0["scaler"])
    gs1 = flatten_tree(g1["scaler"])
    # step 0: gradients reach every zero conv and the scale layer; the inner scaler layers
    # are behind the zero conv (ControlNet: exactly zero at the first step) ...
    for lvl in (1, 2, 3, 4):
        assert np.abs(np.asarray(gs0[f"level_{lvl}/zero_conv/kernel"])).max() > 0
        assert np.abs(np.asarray(gs0[f"level_{lvl}/proj_in/kernel"])).max() == 0
        # ... and after one update they receive gradients too
        assert np.abs(np.asarray(gs1[f"level_{lvl}/proj_in/kernel"])).max() > 0
    assert np.abs(np.asarray(gs0["scale_layer/linear/kernel"])).max() > 0
    assert np.abs(np.asarray(gs0["scale_layer/linear/bias"])).max() > 0
    changed = [k for k, v in flatten_tree(p1["scaler"]).items()
               if not np.array_equal(np.asarray(v), np.asarray(flatten_tree(p["scaler"])[k]))]
    assert any("zero_conv" in k for k in changed) and any("scale_layer" in k for k in changed)
    # after training the scalers are no longer the identity: ratio diagnostics move
    diag = sr.scaler_diagnostics(p2, CFG, x)
    assert all(float(diag[l]["rel_change"]) > 0 for l in (1, 2, 3, 4))


def test_predict_depth_with_prior_and_trace_count(model):
    p = model["params"]
    rng = np.random.default_rng(5)
    rgb = rng.integers(0, 256, (2, 30, 40, 3), dtype=np.uint8)  # -> network input 42 x 56
    raw = rng.uniform(0.4, 2.5, (2, 30, 40)).astype(np.float32)
    raw[0][rng.uniform(size=(30, 40)) > 0.6] = 0.0  # 40% valid: prior used
    raw[1] = 0.0
    raw[1, :2, :3] = 1.0  # 6 valid pixels < min_valid_pixels: fall back
    before = sr._predict_jit._cache_size()
    d, used = sr.predict_depth(p, CFG, rgb, depth_prior=raw, input_size=42)
    d2, used2 = sr.predict_depth(p, CFG, rgb, depth_prior=raw * 1.1, input_size=42)
    assert sr._predict_jit._cache_size() - before == 1
    assert d.shape == (2, 30, 40)
    np.testing.assert_array_equal(np.asarray(used), [True, False])
    # reference: the DAv2 pipeline assembled by hand with the vanilla model (== ours at init)
    xpre = jax.jit(lambda r: dav2.preprocess(r, 42))(rgb)
    assert xpre.shape == X_SHAPE

    @jax.jit
    def resize_and_prior(b, r):  # one program for the two steps after the network
        b = resize_bilinear_align_corners(b[..., None], (30, 40))[..., 0]
        return b, sr.apply_depth_prior(b, r, pred_kind="depth")

    base, (ref, ref_used) = resize_and_prior(model["apply_dav2"](p["depth"], xpre), raw)
    d, base = np.asarray(d), np.asarray(base)  # indexed below: NumPy, not eager JAX slices
    np.testing.assert_array_equal(np.asarray(ref_used), [True, False])
    np.testing.assert_allclose(d, np.asarray(ref), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(d[1], base[1], rtol=1e-5, atol=1e-6)
    v = raw[0] > 0
    assert d[0].min() >= raw[0][v].min() - 1e-4
    assert d[0].max() <= raw[0][v].max() + 1e-4


# ------------------------------------------------------------------ modules


def _np_softmax(a, axis):
    a = a - a.max(axis=axis, keepdims=True)
    e = np.exp(a)
    return e / e.sum(axis=axis, keepdims=True)


def test_efficient_attention_matches_numpy():
    dim, kd, heads = 16, 8, 4
    m = ts.EfficientAttention(dim, kd, kd, heads)
    x = np.random.default_rng(6).normal(size=(2, 3, 5, dim)).astype(np.float32)
    shapes = jax.eval_shape(m.init, jax.random.PRNGKey(0), x)["params"]
    params = _perturb(_zeros(shapes), 7, scale=0.3)
    y = np.asarray(jax.jit(lambda p, x: m.apply({"params": p}, x))(params, x))
    P = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), params)
    out = np.zeros((2, 3, 5, dim))
    dk = kd // heads
    for b in range(2):
        t = x[b].reshape(15, dim).astype(np.float64)  # positions x channels
        Q = t @ P["queries"]["kernel"] + P["queries"]["bias"]
        Kt = t @ P["keys"]["kernel"] + P["keys"]["bias"]
        V = t @ P["values"]["kernel"] + P["values"]["bias"]
        heads_out = []
        for h in range(heads):
            sl = slice(h * dk, (h + 1) * dk)
            q = _np_softmax(Q[:, sl], axis=1)   # over the head's channels
            k = _np_softmax(Kt[:, sl], axis=0)  # over positions
            ctx = np.zeros((dk, dk))
            for i in range(dk):
                for j in range(dk):
                    ctx[i, j] = sum(k[n, i] * V[:, sl][n, j] for n in range(15))
            heads_out.append(q @ ctx)
        att = np.concatenate(heads_out, 1)
        r = att @ P["reprojection"]["kernel"] + P["reprojection"]["bias"] + t
        out[b] = r.reshape(3, 5, dim)
    np.testing.assert_allclose(y, out, rtol=1e-5, atol=1e-5)


def _np_dwconv(x, k, bias, pad):
    B, H, W, C = x.shape
    kh, kw = k.shape[:2]
    xp = np.pad(x, ((0, 0), (pad[0], pad[0]), (pad[1], pad[1]), (0, 0)))
    out = np.zeros_like(x, dtype=np.float64)
    for i in range(H):
        for j in range(W):
            for di in range(kh):
                for dj in range(kw):
                    out[:, i, j, :] += xp[:, i + di, j + dj, :] * k[di, dj, 0, :]
    return out + bias


def test_inception_dwconv_branches():
    dim = 256
    m = ts.InceptionDWConv2d(dim)  # paper: 3x3, 1x11, 11x1 on 32 of 256 channels each
    assert m.split == (160, 32, 32, 32)
    x = np.random.default_rng(8).normal(size=(2, 6, 13, dim)).astype(np.float32)
    shapes = jax.eval_shape(m.init, jax.random.PRNGKey(0), x)["params"]
    params = _perturb(_zeros(shapes), 9, scale=0.2)
    assert params["dwconv_hw"]["kernel"].shape == (3, 3, 1, 32)
    assert params["dwconv_w"]["kernel"].shape == (1, 11, 1, 32)
    assert params["dwconv_h"]["kernel"].shape == (11, 1, 1, 32)
    y = np.asarray(jax.jit(lambda p, x: m.apply({"params": p}, x))(params, x))
    assert y.shape == x.shape
    np.testing.assert_array_equal(y[..., :160], x[..., :160])  # identity share
    P = jax.tree_util.tree_map(np.asarray, params)
    for name, sl, pad in (("dwconv_hw", slice(160, 192), (1, 1)),
                          ("dwconv_w", slice(192, 224), (0, 5)),
                          ("dwconv_h", slice(224, 256), (5, 0))):
        ref = _np_dwconv(x[..., sl], P[name]["kernel"], P[name]["bias"], pad)
        np.testing.assert_allclose(y[..., sl], ref, rtol=1e-5, atol=1e-5, err_msg=name)


def test_token_scaler_zero_init_and_combine_modes(model):
    x = np.random.default_rng(10).normal(size=(2, 5, 7, 16)).astype(np.float32)
    bank = model["params"]["scaler"]  # from sr.init (the real initialisers)
    for lvl, kind in ((1, "attn"), (3, "incep")):
        params = bank[f"level_{lvl}"]
        assert TINY_SCALER.level_kinds[lvl - 1] == kind
        assert params["zero_conv"]["kernel"].shape == (32, 16)
        assert not np.any(np.asarray(params["zero_conv"]["kernel"]))
        assert not np.any(np.asarray(params["zero_conv"]["bias"]))
        assert params["proj_in"]["kernel"].shape == (16, 32)
        assert np.abs(np.asarray(params["proj_in"]["kernel"])).max() > 0  # not all zero
        pert = _perturb(params, 11, scale=0.2)
        for combine in (("add", "mul") if kind == "incep" else ("add",)):
            m = ts.TokenScaler(16, kind, dataclasses.replace(TINY_SCALER, combine=combine))
            f = jax.jit(lambda p, x: m.apply({"params": p}, x, return_delta=True))
            y, d = f(params, x)
            np.testing.assert_array_equal(np.asarray(y), x)  # identity at init
            y, d = f(pert, x)
            expect = x + np.asarray(d) if combine == "add" else x * (1 + np.asarray(d))
            np.testing.assert_allclose(np.asarray(y), expect, rtol=1e-6, atol=1e-6)
            assert np.abs(np.asarray(d)).max() > 0
    blk = ts.InceptConvBlock(32, hidden=8)
    bp = jax.eval_shape(blk.init, jax.random.PRNGKey(1),
                        jax.ShapeDtypeStruct((1, 4, 4, 32), jnp.float32))["params"]
    assert bp["fc1"]["kernel"].shape == (32, 8) and bp["fc2"]["kernel"].shape == (8, 32)
    assert bp["token_mixer"]["dwconv_w"]["kernel"].shape == (1, 11, 1, 4)
    assert bp["token_mixer"]["dwconv_hw"]["kernel"].shape == (3, 3, 1, 4)


def test_dynamic_scale_layer():
    rng = np.random.default_rng(12)
    feats = [rng.normal(size=(3, h, w, 16)).astype(np.float32)
             for h, w in ((16, 20), (8, 10), (4, 5), (2, 3))]
    m = ts.DynamicScaleLayer()
    params = jax.jit(m.init)(jax.random.PRNGKey(0), feats)["params"]
    f = jax.jit(lambda p, fs: m.apply({"params": p}, fs))
    np.testing.assert_array_equal(np.asarray(f(params, feats)), np.ones(3, np.float32))
    np.testing.assert_array_equal(np.asarray(params["gamma"]), [0.25] * 4)
    pert = _perturb(params, 13, scale=0.5)
    s = np.asarray(f(pert, feats))
    P = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), pert)
    pooled = sum(P["gamma"][i] * feats[i].astype(np.float64).mean(axis=(1, 2))
                 for i in range(4))
    ref = pooled @ P["linear"]["kernel"][:, 0] + P["linear"]["bias"][0]
    np.testing.assert_allclose(s, ref, rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------ depth prior


def _np_prior(pred, raw, kind):
    out = pred.astype(np.float64).copy()
    for b in range(pred.shape[0]):
        v = raw[b] > 0
        dmin, dmax = raw[b][v].min(), raw[b][v].max()
        q = 1.0 / pred[b].astype(np.float64) if kind == "depth" else pred[b].astype(np.float64)
        n = (q - q.min()) / (q.max() - q.min())
        out[b] = 1.0 / ((n / dmin - n / dmax) + 1.0 / dmax)  # the paper's D_s
    return out


@pytest.mark.parametrize("kind", ["depth", "disparity"])
def test_depth_prior_formula_and_fallback(kind):
    rng = np.random.default_rng(14)
    Z = rng.uniform(0.5, 4.0, (3, 20, 24)).astype(np.float32)  # true depth
    pred = (0.37 * Z if kind == "depth" else 2.0 / Z).astype(np.float32)  # up to scale
    raw = Z.copy()
    raw[rng.uniform(size=Z.shape) > 0.5] = 0.0
    for b in range(3):  # the sensor sees the true extremes
        raw[b].flat[np.argmin(Z[b])] = Z[b].min()
        raw[b].flat[np.argmax(Z[b])] = Z[b].max()
    raw[2] = 0.0  # image 2: no valid raw depth at all
    raw[2, 0, 0] = np.nan
    jf = jax.jit(lambda p, r: sr.apply_depth_prior(p, r, pred_kind=kind))
    for f in (lambda p, r: sr.apply_depth_prior(p, r, pred_kind=kind), jf):
        ds, used = f(pred, raw)
        ds = np.asarray(ds)  # sliced below: NumPy, not eager JAX slices
        np.testing.assert_array_equal(np.asarray(used), [True, True, False])
        ref = _np_prior(pred[:2], raw[:2], kind)
        np.testing.assert_allclose(ds[:2], ref, rtol=1e-5)
        np.testing.assert_allclose(ds[:2], Z[:2], rtol=1e-4)  # scale recovered
        np.testing.assert_array_equal(ds[2], pred[2])  # fallback, untouched
        assert np.all(np.isfinite(ds))
    # few valid pixels (below min_valid_pixels / min_valid_fraction) -> fallback
    sparse = np.zeros_like(raw)
    sparse[:, :3, :3] = 1.5
    sparse[:, 0, 0] = 0.8
    _, used = sr.apply_depth_prior(pred, sparse, pred_kind=kind, min_valid_pixels=10)
    np.testing.assert_array_equal(np.asarray(used), [False] * 3)
    _, used = sr.apply_depth_prior(pred, sparse, pred_kind=kind, min_valid_pixels=9)
    np.testing.assert_array_equal(np.asarray(used), [True] * 3)
    _, used = sr.apply_depth_prior(pred, sparse, pred_kind=kind, min_valid_pixels=9,
                                   min_valid_fraction=0.5)
    np.testing.assert_array_equal(np.asarray(used), [False] * 3)
    # single image (jitted: eager, the new shapes would compile each op again)
    d1, u1 = jf(pred[0], raw[0])
    assert d1.shape == (20, 24) and bool(u1)


# ------------------------------------------------------------------ accounting


def _expected_scaler_count(C, c: ts.TokenScalerConfig):
    T, A, I = c.token_dim, c.attn_hidden, c.incep_hidden
    g = int(T * c.incep_branch_ratio)
    common = (C * T + T) + 2 * T + (T * C + C)  # proj_in, norm, zero_conv
    attn = common + 3 * (T * A + A) + (A * T + T)
    incep = (common + (9 * g + g) + 2 * (c.incep_band_kernel * g + g) + 2 * T
             + (T * I + I) + (I * T + T))
    return attn, incep


@pytest.mark.parametrize("encoder, width", [("vits", 64), ("vitb", 128), ("vitl", 256)])
def test_param_accounting(encoder, width):
    cfg = sr.SingRefDepthConfig(depth=dav2.get_config(encoder, metric=True, max_depth=19.0))
    counts = sr.count_params(cfg)
    attn, incep = _expected_scaler_count(width, cfg.scaler)
    assert counts["scaler_levels"] == {"level_1": attn, "level_2": attn,
                                       "level_3": incep, "level_4": incep}
    assert counts["scale_layer"] == 4 + width + 1
    assert counts["trainable"] == 2 * attn + 2 * incep + 4 + width + 1
    assert counts["depth"] == sum(int(np.prod(s)) for s in dav2.param_shapes(cfg.depth).values())
    assert counts["ratio"] < 0.03  # "lightweight": a few percent of the frozen model at most


def test_ablation_configs_param_trees():
    no_ts = CFG.replace(use_token_scaler=False)
    tree = jax.eval_shape(lambda k: sr._init_scaler(k, no_ts), jax.random.PRNGKey(0))
    assert sorted(tree) == ["scale_layer"]
    no_sa = CFG.replace(use_dynamic_scale=False)
    tree = jax.eval_shape(lambda k: sr._init_scaler(k, no_sa), jax.random.PRNGKey(0))
    assert sorted(tree) == ["level_1", "level_2", "level_3", "level_4"]


# ------------------------------------------------------------------ bad input


def test_bad_input_names_the_argument(model):
    p, x = model["params"], model["x"]
    with pytest.raises(ValueError, match="params"):
        sr.apply({"depth": p["depth"]}, CFG, x)
    with pytest.raises(ValueError, match="x"):
        sr.apply(p, CFG, np.asarray(x)[..., :2])
    with pytest.raises(ValueError, match="depth_prior"):
        sr.predict_depth(p, CFG, np.zeros((2, 30, 40, 3), np.uint8),
                         depth_prior=np.zeros((2, 30, 41), np.float32), input_size=28)
    with pytest.raises(ValueError, match="raw"):
        sr.apply_depth_prior(np.ones((4, 5), np.float32), np.ones((4, 6), np.float32))
    with pytest.raises(ValueError, match="pred_kind"):
        sr.apply_depth_prior(np.ones((4, 5), np.float32), np.ones((4, 5), np.float32),
                             pred_kind="inverse")
    with pytest.raises(ValueError, match="depth_params"):
        sr.init(jax.random.PRNGKey(0), CFG, depth_params={"pretrained": {}})
    with pytest.raises(ValueError, match="level_kinds"):
        ts.TokenScalerConfig(level_kinds=("attn", "conv", "incep", "incep"))
    with pytest.raises(ValueError, match="attn_hidden"):
        ts.TokenScalerConfig(attn_hidden=130)
    with pytest.raises(ValueError, match="combine"):
        ts.TokenScalerConfig(combine="gate")
    with pytest.raises(ValueError, match="level"):
        ts.apply_level(p["scaler"], TINY_SCALER, 16, 5, np.zeros((1, 2, 2, 16), np.float32))
    with pytest.raises(ValueError, match="x"):
        ts.apply_level(p["scaler"], TINY_SCALER, 16, 1, np.zeros((1, 2, 2, 8), np.float32))
    with pytest.raises(ValueError, match="min_valid_pixels"):
        sr.DepthPriorConfig(min_valid_pixels=1)
    with pytest.raises(ValueError, match="cfg"):
        sr.apply(p, TINY_DAV2, x)
