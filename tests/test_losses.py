"""Property tests of singref6d_jax.losses (hypothesis), eager and jitted, plus NumPy
transcriptions of every formula and x64 gradient checks."""

from __future__ import annotations

import collections

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from jax.test_util import check_grads

from singref6d_jax import losses as L

jax.config.update("jax_default_matmul_precision", "highest")

SETTINGS = settings(max_examples=12, deadline=None, derandomize=True)
# An eager op compiles once per shape (tens of ms each, hundreds of ops in the losses), so
# the fixed cases below use these shapes too wherever their geometry allows.
SHAPES = [(1, 6, 7), (2, 8, 5)]

# ------------------------------------------------------------------ jitted, trace-counted

TRACES: collections.Counter = collections.Counter()


def _counted_jit(name, fn):
    def traced(*args):
        TRACES[(name, tuple(np.shape(a) for a in args))] += 1
        return fn(*args)
    return jax.jit(traced)


CFG = L.DepthLossConfig()
LOSSES = {
    "ssi": lambda p, g, v, img, K: L.ssi_loss(p, g, v),
    "reg": lambda p, g, v, img, K: L.gradient_reg_loss(p, g, v, scales=4),
    "berhu": lambda p, g, v, img, K: L.berhu_loss(p, g, v, c_frac=0.1),
    "global": lambda p, g, v, img, K: L.global_loss(p, g, v),
    "scale": lambda p, g, v, img, K: L.scale_loss(p, g, v, eta=0.2),
    "edge": lambda p, g, v, img, K: L.edge_loss(p, g, v, img, sigma=1.0),
    "norm": lambda p, g, v, img, K: L.normal_loss(p, g, v, K, lam=1.0),
    "total": lambda p, g, v, img, K: L.total_depth_loss(p, g, v, None, img, K, CFG)[0],
}
# The jitted losses are one program (one compile per shape instead of eight, in which XLA
# shares what the total has in common with the others); its gradients another.
ALL_JIT = _counted_jit("all", lambda *a: {name: f(*a) for name, f in LOSSES.items()})
GRAD_JIT = _counted_jit("grad", lambda *a: {name: jax.grad(f)(*a)
                                            for name, f in LOSSES.items()})


def _both(name, *args):
    """Evaluate eagerly and jitted; check they agree and that the jit traced once."""
    a = float(LOSSES[name](*args))
    b = float(ALL_JIT(*args)[name])
    key = ("all", tuple(np.shape(x) for x in args))
    assert TRACES[key] == 1, f"traced {TRACES[key]} times for shapes {key[1]}"
    np.testing.assert_allclose(a, b, rtol=2e-5, atol=1e-6)
    return a


# ------------------------------------------------------------------ inputs


def _case(shape, seed, min_valid=0.25):
    """One random problem: prediction, ground truth, validity, image and intrinsics."""
    rng = np.random.default_rng(seed)
    B, H, W = shape
    gt = rng.uniform(0.5, 3.0, shape)
    pred = gt + rng.normal(0.0, 0.3, shape)
    valid = rng.uniform(size=shape) > min_valid
    image = rng.uniform(size=shape + (3,))
    f = rng.uniform(5.0, 20.0, B)
    K = np.zeros((B, 3, 3))
    K[:, 0, 0] = f
    K[:, 1, 1] = f * rng.uniform(0.9, 1.1, B)
    K[:, 0, 2] = W / 2 + rng.uniform(-1, 1, B)
    K[:, 1, 2] = H / 2 + rng.uniform(-1, 1, B)
    K[:, 2, 2] = 1.0
    return {"pred": pred.astype(np.float32), "gt": gt.astype(np.float32), "valid": valid,
            "image": image.astype(np.float32), "K": K.astype(np.float32), "rng": rng}


@st.composite
def cases(draw, min_valid=0.25, shapes=tuple(SHAPES)):
    shape = draw(st.sampled_from(shapes))
    return _case(shape, draw(st.integers(0, 2 ** 31 - 1)), min_valid)


def _args(c, pred=None, valid=None):
    return (c["pred"] if pred is None else pred, c["gt"],
            c["valid"] if valid is None else valid, c["image"], c["K"])


# ------------------------------------------------------------------ NumPy transcriptions


def np_ssi(p, g, m):
    sse, cnt, st_ = 0.0, 0, []
    for b in range(p.shape[0]):
        pb, gb = p[b][m[b]].astype(np.float64), g[b][m[b]].astype(np.float64)
        if pb.size >= 2 and np.ptp(pb) > 0:
            A = np.stack([pb, np.ones_like(pb)], 1)
            s, t = np.linalg.solve(A.T @ A, A.T @ gb)
        else:
            s, t = 0.0, (gb.mean() if gb.size else 0.0)
        st_.append((s, t))
        sse += np.sum((s * pb + t - gb) ** 2)
        cnt += pb.size
    return (sse / (2 * cnt) if cnt else 0.0), st_


def np_reg(p, g, m, K=4):
    total = 0.0
    r = (p.astype(np.float64) - g) * m
    for k in range(K):
        s = 2 ** k
        rk, mk = r[:, ::s, ::s], m[:, ::s, ::s]
        acc = 0.0
        for b in range(rk.shape[0]):
            for i in range(rk.shape[1]):
                for j in range(rk.shape[2]):
                    if j + 1 < rk.shape[2] and mk[b, i, j] and mk[b, i, j + 1]:
                        acc += abs(rk[b, i, j + 1] - rk[b, i, j])
                    if i + 1 < rk.shape[1] and mk[b, i, j] and mk[b, i + 1, j]:
                        acc += abs(rk[b, i + 1, j] - rk[b, i, j])
        n = mk.sum()
        total += acc / n if n else 0.0
    return total


def np_berhu(p, g, m, frac=0.1):
    acc, cnt = 0.0, 0
    for b in range(p.shape[0]):
        e = np.abs(g[b].astype(np.float64) - p[b])[m[b]]
        if e.size == 0:
            continue
        c = frac * e.max()
        for x in e:
            acc += x if (x <= c or c == 0) else (x * x + c * c) / (2 * c)
        cnt += e.size
    return acc / cnt if cnt else 0.0


def np_scale(p, g, m, eta=0.2):
    e = (p.astype(np.float64) - g)[m]
    return float(np.mean(e ** 2 / (1 + eta * np.abs(e)))) if e.size else 0.0


def np_edge(p, g, m, img, sigma=1.0):
    """The interior rule: all three stencil pixels in ``m`` (= :func:`np_edge_sites` with
    ``m`` as both the valid and the object mask)."""
    return np_edge_sites(p, g, m, m, img, sigma)


def np_normal(p, g, m, K, lam=1.0):
    B, H, W = p.shape
    acc, cnt = 0.0, 0
    for b in range(B):
        Kinv = np.linalg.inv(K[b].astype(np.float64))

        def P(d, i, j):
            return d[b, i, j] * (Kinv @ np.array([j, i, 1.0]))

        for i in range(H - 1):
            for j in range(W - 1):
                if not (m[b, i, j] and m[b, i, j + 1] and m[b, i + 1, j]):
                    continue
                deg = False
                for d in (p, g):
                    pu, pv = P(d, i, j + 1) - P(d, i, j), P(d, i + 1, j) - P(d, i, j)
                    # degenerate: P_u, P_v parallel within sin = 1e-3 (the documented rule)
                    deg |= bool(np.linalg.norm(np.cross(pu, pv))
                                <= 1e-3 * np.linalg.norm(pu) * np.linalg.norm(pv))
                if deg:
                    continue
                n1 = np.cross(P(p, i, j + 1) - P(p, i, j), P(p, i + 1, j) - P(p, i, j))
                n2 = np.cross(P(g, i, j + 1) - P(g, i, j), P(g, i + 1, j) - P(g, i, j))
                cos = n1 @ n2 / (np.linalg.norm(n1) * np.linalg.norm(n2))
                gg = np.hypot(g[b, i, j + 1] - g[b, i, j], g[b, i + 1, j] - g[b, i, j])
                acc += np.exp(-lam * gg) * (1 - cos)
                cnt += 1
    return acc / cnt if cnt else 0.0


def np_global(p, g, m, w_reg=0.5, alpha=0.9):
    ssi, st_ = np_ssi(p, g, m)
    aligned = np.stack([s * p[b].astype(np.float64) + t for b, (s, t) in enumerate(st_)])
    return ssi + w_reg * np_reg(aligned, g, m) + alpha * np_berhu(p, g, m)


def np_total(p, g, m, img, K):
    return (np_global(p, g, m) + 1.0 * np_scale(p, g, m) + 0.7 * np_edge(p, g, m, img)
            + 0.6 * np_normal(p, g, m, K))


NP = {
    "ssi": lambda p, g, m, img, K: np_ssi(p, g, m)[0],
    "reg": lambda p, g, m, img, K: np_reg(p, g, m),
    "berhu": lambda p, g, m, img, K: np_berhu(p, g, m),
    "global": lambda p, g, m, img, K: np_global(p, g, m),
    "scale": lambda p, g, m, img, K: np_scale(p, g, m),
    "edge": lambda p, g, m, img, K: np_edge(p, g, m, img),
    "norm": lambda p, g, m, img, K: np_normal(p, g, m, K),
    "total": np_total,
}


# ------------------------------------------------------------------ properties


@settings(max_examples=8, deadline=None, derandomize=True)
@given(cases())
def test_agrees_with_numpy_transcription(c):
    args = _args(c)
    for name in LOSSES:
        ours = _both(name, *args)
        ref = NP[name](*args)
        np.testing.assert_allclose(ours, ref, rtol=2e-4, atol=1e-6, err_msg=name)


@SETTINGS
@given(cases(), st.floats(0.2, 5.0), st.floats(-2.0, 2.0))
def test_ssi_invariant_to_positive_affine_maps(c, a, b):
    base = _both("ssi", *_args(c))
    mapped = _both("ssi", *_args(c, pred=(a * c["pred"] + b).astype(np.float32)))
    np.testing.assert_allclose(mapped, base, rtol=2e-4, atol=1e-6)
    assert base > 0.0  # noisy prediction: not trivially zero


@SETTINGS
@given(cases())
def test_every_loss_is_zero_and_minimal_at_identity(c):
    exact = _args(c, pred=c["gt"])
    noisy = _args(c)
    for name in LOSSES:
        z = _both(name, *exact)
        n = _both(name, *noisy)
        assert abs(z) <= 1e-6, (name, z)
        assert n > z, (name, n, z)


@SETTINGS
@given(cases(), st.floats(0.3, 4.0))
def test_normal_loss_invariant_to_positive_rescaling(c, k):
    base = _both("norm", *_args(c))
    scaled = _both("norm", *_args(c, pred=(k * c["pred"]).astype(np.float32)))
    np.testing.assert_allclose(scaled, base, rtol=2e-4, atol=1e-6)
    of_gt = _both("norm", *_args(c, pred=(k * c["gt"]).astype(np.float32)))
    assert abs(of_gt) <= 1e-5
    assert base > 1e-4


@SETTINGS
@given(cases(), st.floats(-3.0, 3.0))
def test_edge_and_gradient_terms_invariant_to_shift(c, shift):
    shifted = (c["pred"] + np.float32(shift)).astype(np.float32)
    for name in ("edge", "reg"):
        base = _both(name, *_args(c))
        moved = _both(name, *_args(c, pred=shifted))
        np.testing.assert_allclose(moved, base, rtol=1e-4, atol=1e-5, err_msg=name)
        assert base > 0


@SETTINGS
@given(cases(), st.floats(1e-4, 1e-2), st.floats(1e3, 1e4))
def test_scale_loss_is_mse_for_small_and_linear_for_large_errors(c, small, large):
    eta = 0.2
    g, v = c["gt"], c["valid"]
    sign = np.where(c["rng"].uniform(size=g.shape) > 0.5, 1.0, -1.0).astype(np.float32)
    e_small = (sign * small).astype(np.float32)
    got = _both("scale", *_args(c, pred=g + e_small))
    mse = float(np.mean((g + e_small - g)[v].astype(np.float64) ** 2))
    # 1/(1 + eta |e|) >= 1 - eta |e|: relative deviation from MSE below eta * |e|
    assert abs(got - mse) <= 1.5 * eta * small * mse + 1e-12
    # large errors: L ~ |e| / eta, i.e. growth is linear (doubling e doubles L)
    l1 = _both("scale", *_args(c, pred=(g + sign * large).astype(np.float32)))
    l2 = _both("scale", *_args(c, pred=(g + sign * 2 * large).astype(np.float32)))
    np.testing.assert_allclose(l1, large / eta, rtol=5e-3)
    np.testing.assert_allclose(l2 / l1, 2.0, rtol=5e-3)


BERHU_JIT = _counted_jit("berhu_pointwise", L.berhu_pointwise)


@SETTINGS
@given(st.floats(1e-3, 10.0), st.floats(1e-6, 1e-3))
def test_berhu_continuous_at_c(c, rel):
    delta = c * rel
    f = BERHU_JIT
    for fn in (L.berhu_pointwise, f):
        at = float(fn(jnp.float32(c), jnp.float32(c)))
        below = float(fn(jnp.float32(c - delta), jnp.float32(c)))
        above = float(fn(jnp.float32(c + delta), jnp.float32(c)))
        np.testing.assert_allclose(at, c, rtol=1e-6)
        # value and slope (1 on both sides) continuous: jumps bounded by ~ delta
        assert abs(above - at) <= 1.01 * delta + 1e-6 * c
        assert abs(at - below) <= 1.01 * delta + 1e-6 * c
        ga = float(jax.grad(fn)(jnp.float32(c + delta), jnp.float32(c)))
        gb = float(jax.grad(fn)(jnp.float32(c - delta), jnp.float32(c)))
        assert abs(ga - gb) <= 2 * rel + 1e-5
    assert TRACES[("berhu_pointwise", ((), ()))] == 1
    # the quadratic branch really is quadratic above c (not the L1 branch)
    np.testing.assert_allclose(float(L.berhu_pointwise(jnp.float32(3 * c), jnp.float32(c))),
                               5 * c, rtol=1e-5)


def _grad_all(name, args):
    return np.asarray(jax.grad(lambda p: LOSSES[name](p, *args[1:]))(jnp.asarray(args[0])))


def _degenerate(c):
    """The prediction/validity combinations every loss must survive: zero error, garbage
    (NaN / inf) in the masked pixels, an empty mask, and both."""
    g, v = c["gt"], c["valid"]
    # garbage in masked pixels must not leak into values or gradients
    pred_bad = np.where(v, c["pred"], np.float32(np.nan)).astype(np.float32)
    pred_bad[~v & (c["rng"].uniform(size=v.shape) > 0.5)] = np.inf
    empty = np.zeros_like(v)
    return ((g, v), (pred_bad, v), (c["pred"], empty), (pred_bad, empty))


# the gradient tests and test_constant_prediction_is_finite share one shape (batch 2)
@settings(max_examples=3, deadline=None, derandomize=True)
@given(cases(shapes=SHAPES[1:]))
def test_gradients_finite_at_zero_error_masked_pixels_and_empty_masks(c):
    """Jitted gradients (traced once per shape) on hypothesis' problems; the eager ones are
    the next test's, on a fixed problem (op-by-op gradients cost seconds each)."""
    for pred, valid in _degenerate(c):
        args = (pred, c["gt"], valid, c["image"], c["K"])
        grads = GRAD_JIT(*args)
        assert TRACES[("grad", tuple(np.shape(a) for a in args))] == 1
        for name in LOSSES:
            val = _both(name, *args)
            assert np.isfinite(val), name
            gr = np.asarray(grads[name])
            assert np.all(np.isfinite(gr)), name
            assert np.all(gr[~valid] == 0), name  # masked pixels get no gradient
            if not valid.any():
                assert val == 0.0, name
    # non-degenerate: a noisy prediction does produce a gradient on valid pixels
    grads = GRAD_JIT(*_args(c))
    for name in LOSSES:
        assert np.abs(np.asarray(grads[name])).max() > 0, name


def test_eager_gradients_equal_jitted_at_masked_pixels_and_empty_masks():
    """Op-by-op (eager) gradients on a fixed problem: finite, zero at masked pixels, and
    equal to the jitted ones."""
    c = _case(SHAPES[1], seed=11)
    for pred, valid in _degenerate(c):
        args = (pred, c["gt"], valid, c["image"], c["K"])
        grads = GRAD_JIT(*args)
        for name in LOSSES:
            eager = _grad_all(name, args)
            assert np.all(np.isfinite(eager)), name
            assert np.all(eager[~valid] == 0), name
            np.testing.assert_allclose(eager, np.asarray(grads[name]), rtol=2e-4, atol=1e-6,
                                       err_msg=name)
    for name in LOSSES:
        assert np.abs(_grad_all(name, _args(c))).max() > 0, name


X64_FNS = {
    "ssi": lambda x, g, v, img, K: L.ssi_loss(x, g, v),
    "reg": lambda x, g, v, img, K: L.gradient_reg_loss(x, g, v),
    "scale": lambda x, g, v, img, K: L.scale_loss(x, g, v),
    "edge": lambda x, g, v, img, K: L.edge_loss(x, g, v, img),
    "norm": lambda x, g, v, img, K: L.normal_loss(x, g, v, K),
}
# one program for the five and BerHu (check_grads' jvp and linearization of it are then
# traced and compiled once, not per loss)
X64_JIT = jax.jit(lambda x, g, v, img, K: dict(
    {name: f(x, g, v, img, K) for name, f in X64_FNS.items()}, berhu=L.berhu_loss(x, g, v)))
# jitted: op by op, the second-order check compiles 66 tiny float64 programs (jitted: 13)
BERHU_X64 = jax.jit(lambda x: L.berhu_pointwise(x, 0.5))


@settings(max_examples=2, deadline=None, derandomize=True)
@given(cases(min_valid=0.1, shapes=SHAPES[:1]))
def test_x64_gradient_checks(c):
    with jax.enable_x64(True):
        p = jnp.asarray(c["pred"], jnp.float64)
        g = jnp.asarray(c["gt"], jnp.float64)
        v, img = c["valid"], jnp.asarray(c["image"], jnp.float64)
        K = jnp.asarray(c["K"], jnp.float64)

        def loss(name):
            return lambda x: X64_JIT(x, g, v, img, K)[name]

        for name in X64_FNS:
            f = loss(name)
            assert f(p).dtype == jnp.float64, name
            check_grads(f, (p,), order=1, modes=("fwd", "rev"), eps=1e-6, atol=1e-5,
                        rtol=1e-5)
        # BerHu pointwise with a fixed threshold (away from the kink at |e| = c)
        e = jnp.asarray(c["rng"].uniform(-2, 2, (20,)), jnp.float64)
        check_grads(BERHU_X64, (e,), order=2, eps=1e-6)
        # BerHu loss: c is a stop-gradient statistic, so its gradient is the pointwise
        # derivative at fixed c, averaged over the valid pixels
        gr = np.asarray(jax.grad(loss("berhu"))(p))
        e_np = np.asarray(g) - np.asarray(p)
        ref = np.zeros_like(e_np)
        n = v.sum()
        for b in range(e_np.shape[0]):
            cb = 0.1 * np.abs(e_np[b][v[b]]).max()
            d = np.where(np.abs(e_np[b]) <= cb, -np.sign(e_np[b]), -e_np[b] / cb)
            ref[b] = np.where(v[b], d / n, 0.0)
        np.testing.assert_allclose(gr, ref, rtol=1e-9, atol=1e-12)


# ------------------------------------------------------------------ fixed cases


def test_ssi_scale_shift_recovered():
    rng = np.random.default_rng(0)
    g = rng.uniform(1, 3, SHAPES[1]).astype(np.float32)
    v = np.ones(g.shape, bool)
    p = (g - 0.7) / 2.5  # gt = 2.5 * p + 0.7
    s, t = L.ssi_align(p, g, v)
    np.testing.assert_allclose(np.asarray(s), [2.5, 2.5], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(t), [0.7, 0.7], rtol=1e-5, atol=1e-5)


def test_constant_prediction_is_finite():
    g = np.linspace(1, 2, np.prod(SHAPES[1]), dtype=np.float32).reshape(SHAPES[1])
    p = np.full_like(g, 1.3)
    v = np.ones(g.shape, bool)
    s, t = L.ssi_align(p, g, v)
    np.testing.assert_array_equal(np.asarray(s), [0.0, 0.0])
    np.testing.assert_allclose(np.asarray(t), g.mean((1, 2)), rtol=1e-6)
    val = L.ssi_loss(p, g, v)
    np.testing.assert_allclose(float(val), 0.5 * np.mean((g - g.mean((1, 2), keepdims=True)) ** 2),
                               rtol=1e-5)
    gr = jax.grad(L.ssi_loss)(jnp.asarray(p), g, v)
    assert np.all(np.isfinite(np.asarray(gr)))


def test_total_uses_object_mask_for_local_terms():
    rng = np.random.default_rng(1)
    shape = (1, 6, 7)
    g = rng.uniform(1, 2, shape).astype(np.float32)
    v = np.ones(shape, bool)
    obj = np.zeros(shape, bool)
    obj[:, 1:4, 1:5] = True
    p = g.copy()
    p[~obj] += 0.5  # errors only outside the object
    img = rng.uniform(size=shape + (3,)).astype(np.float32)
    K = np.array([[10, 0, 3], [0, 10, 3], [0, 0, 1]], np.float32)
    _, parts = L.total_depth_loss(p, g, v, obj, img, K)
    for k in ("scale", "norm"):
        assert float(parts[k]) == pytest.approx(0.0, abs=1e-6), k
    assert float(parts["berhu"]) > 0.0
    # L_edge sees the depth step at the silhouette by default (the error just outside the
    # object changes it), and nothing outside the object with edge_sites="interior"
    assert float(parts["edge"]) > 1e-3
    _, parts_in = L.total_depth_loss(p, g, v, obj, img, K,
                                     L.DepthLossConfig(edge_sites="interior"))
    assert float(parts_in["edge"]) == pytest.approx(0.0, abs=1e-6)
    _, parts_all = L.total_depth_loss(p, g, v, None, img, K)
    assert float(parts_all["scale"]) > 0.0
    tot, parts = L.total_depth_loss(p, g, v, obj, img, K)
    np.testing.assert_allclose(
        float(tot), float(parts["ssi"] + 0.5 * parts["reg"] + 0.9 * parts["berhu"]
                          + parts["scale"] + 0.7 * parts["edge"] + 0.6 * parts["norm"]),
        rtol=1e-6)


def test_uint8_image_matches_float_image():
    rng = np.random.default_rng(2)
    shape = SHAPES[1]
    g = rng.uniform(1, 2, shape).astype(np.float32)
    p = g + rng.normal(0, 0.1, shape).astype(np.float32)
    v = np.ones(shape, bool)
    img8 = rng.integers(0, 256, shape + (3,), dtype=np.uint8)
    a = L.edge_loss(p, g, v, img8)
    b = L.edge_loss(p, g, v, img8.astype(np.float32) / 255.0)
    np.testing.assert_allclose(float(a), float(b), rtol=1e-6)
    # the grey image is the BT.601 luma: RGB, its luma as one channel, and [B, H, W] agree
    y = img8.astype(np.float32) / 255.0 @ np.array([0.299, 0.587, 0.114], np.float32)
    for grey in (y[..., None], y):
        np.testing.assert_allclose(float(L.edge_loss(p, g, v, grey)), float(b), rtol=1e-5)
    with pytest.raises(ValueError, match="image: got 2 channels"):
        L.edge_loss(p, g, v, np.ones(shape + (2,), np.float32))


@pytest.mark.parametrize("bad, arg", [
    (dict(gt=np.ones((2, 7, 5), np.float32)), "gt"),
    (dict(valid=np.ones((2, 7, 6), bool)), "valid"),
    (dict(pred=np.ones((8, 5), np.float32)), "pred"),
    (dict(K=np.eye(4, dtype=np.float32)), "K"),
    (dict(K=np.ones((3, 3, 3), np.float32)), "K"),
    (dict(image=np.ones((2, 8, 4, 3), np.float32)), "image"),
    (dict(obj_mask=np.ones((2, 8), bool)), "obj_mask"),
])
def test_bad_input_names_the_argument(bad, arg):
    kw = dict(pred=np.ones(SHAPES[1], np.float32), gt=np.ones(SHAPES[1], np.float32),
              valid=np.ones(SHAPES[1], bool), obj_mask=None,
              image=np.ones(SHAPES[1] + (3,), np.float32),
              K=np.eye(3, dtype=np.float32))
    kw.update(bad)
    with pytest.raises(ValueError, match=arg):
        L.total_depth_loss(kw["pred"], kw["gt"], kw["valid"], kw["obj_mask"], kw["image"],
                           kw["K"])
    if arg in ("gt", "valid", "pred"):
        for f in (L.ssi_loss, L.gradient_reg_loss, L.berhu_loss, L.scale_loss):
            with pytest.raises(ValueError, match=arg):
                f(kw["pred"], kw["gt"], kw["valid"])
    if arg == "K":
        with pytest.raises(ValueError, match="K"):
            L.normal_loss(kw["pred"], kw["gt"], kw["valid"], kw["K"])


@pytest.mark.parametrize("field, value", [("w_edge", -1.0), ("eta", float("nan")),
                                          ("reg_scales", 0), ("berhu_c_frac", 0.0),
                                          ("edge_sites", "outline"), ("edge_sites", None)])
def test_bad_config(field, value):
    with pytest.raises(ValueError, match=field):
        L.DepthLossConfig(**{field: value})


# ------------------------------------------------------------------ L_norm degenerate normals


def _zeros_case(dtype):
    """A tilted plane, predicted 10 % too far, with the prediction exactly 0 on every other
    pixel (a checkerboard): every site whose anchor is non-zero has both neighbours at 0, so
    its predicted ``P_u = P_v = -P`` and the true normal ``P_u x P_v`` is exactly 0."""
    ii, jj = np.meshgrid(np.arange(6), np.arange(7), indexing="ij")
    gt = (1.0 + 0.05 * ii + 0.03 * jj)[None]
    pred = np.where(((ii + jj) % 2 == 1)[None], 0.0, 1.1 * gt)
    K = np.array([[10.0, 0, 3], [0, 10.0, 2.5], [0, 0, 1]])
    return pred.astype(dtype), gt.astype(dtype), np.ones(gt.shape, bool), K.astype(dtype)


NORM_VG = jax.jit(jax.value_and_grad(lambda p, g, v, K: L.normal_loss(p, g, v, K)))


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_normal_loss_drops_parallel_tangents_with_a_bounded_gradient(dtype):
    # before: the cross product's rounding residual (~1e-10 m^2 in float32, ~1e-17 in
    # float64) passed the absolute |n|^2 > 1e6 tiny test, 1 - cos was noise (0.716 in
    # float32, 0.721 in float64) and max |grad| was 2.4e6 (float32) / 1.7e15 (float64)
    p, g, v, K = _zeros_case(dtype)
    with jax.enable_x64(dtype == np.float64):
        val, gr = NORM_VG(jnp.asarray(p), jnp.asarray(g), v, jnp.asarray(K))
        assert val.dtype == dtype
        val, gr = float(val), np.asarray(gr)
    assert np.all(np.isfinite(gr))
    # the kept sites (anchor at 0, neighbours non-zero: P_u, P_v along two different
    # rays, sin ~0.1) have gradients ~3e-3; 1.0 is far below the old 1e6..1e15
    assert np.abs(gr).max() < 1.0
    # the value is that of the independent transcription (degenerate sites dropped), the
    # same in both precisions
    ref = np_normal(p.astype(np.float64), g.astype(np.float64), v, K[None].astype(np.float64))
    assert 0.1 < ref < 1.0
    np.testing.assert_allclose(val, ref, rtol=1e-5)
    # a prediction that is 0 everywhere: every site degenerate -> exactly 0, zero gradient
    with jax.enable_x64(dtype == np.float64):
        val0, gr0 = NORM_VG(jnp.zeros_like(jnp.asarray(p)), jnp.asarray(g), v, jnp.asarray(K))
    assert float(val0) == 0.0 and np.all(np.asarray(gr0) == 0.0)


@st.composite
def zero_cases(draw):
    c = draw(cases())
    zero = c["rng"].uniform(size=c["pred"].shape) < draw(st.floats(0.0, 0.5))
    c["pred"] = np.where(zero, np.float32(0.0), c["pred"]).astype(np.float32)
    return c


# both weights in one program (lam only changes the weight): half the compiles
NORM_JIT = jax.jit(lambda p, g, v, K: [L.normal_loss(p, g, v, K, lam=lam)
                                        for lam in (0.0, 1.0)])


@settings(max_examples=25, deadline=None, derandomize=True)
@given(zero_cases(), st.floats(-3.0, 3.0), st.booleans())
def test_normal_loss_scale_invariance_under_jit(c, log10_k, x64):
    """Paper: L_norm = 1/M sum exp(-lam |grad d|) (1 - cos(n_pred, n_gt)). The cosine is
    invariant to any k > 0 times either depth; the weight is a function of gt alone, so the
    loss is invariant to k * pred always, and to (k * pred, k * gt) when lam = 0 (not for
    lam > 0: the weight sees |grad gt| in metres). Exact zeros in the prediction included:
    the degeneracy test is relative, so the set of kept sites does not depend on k."""
    k = 10.0 ** log10_k
    dt = np.float64 if x64 else np.float32
    p, g, v, K = (c["pred"].astype(dt), c["gt"].astype(dt), c["valid"], c["K"].astype(dt))
    with jax.enable_x64(x64):
        base0, base1 = map(float, NORM_JIT(p, g, v, K))
        both = float(NORM_JIT((k * p).astype(dt), (k * g).astype(dt), v, K)[0])
        pred_only = float(NORM_JIT((k * p).astype(dt), g, v, K)[1])
    tol = dict(rtol=1e-4, atol=1e-6) if dt == np.float32 else dict(rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(both, base0, **tol)
    np.testing.assert_allclose(pred_only, base1, **tol)
    assert base0 > 1e-4  # a noisy prediction: not trivially 0


# ------------------------------------------------------------------ L_edge at the silhouette


def _silhouette_case():
    """A box 1 m away in front of a wall at 2 m (all depth valid); the prediction has the
    box's shape right but puts it 0.1 m too far: only the depth step at the outline is
    wrong. Uniform grey image (weight exp(0) = 1)."""
    H, W = 9, 10
    g = np.full((1, H, W), 2.0, np.float32)
    obj = np.zeros((1, H, W), bool)
    obj[:, 3:6, 2:7] = True
    g[obj] = 1.0
    p = np.where(obj, g + 0.1, g).astype(np.float32)
    return p, g, np.ones_like(obj), obj, np.full((1, H, W, 3), 0.5, np.float32)


def np_edge_sites(p, g, valid, obj, img, sigma=1.0):
    """The documented silhouette rule, transcribed: stencil pixels all valid, at least
    one in the object."""
    grey = img.astype(np.float64) @ np.array([0.299, 0.587, 0.114])   # BT.601 luma
    e = p.astype(np.float64) - g
    acc, cnt = 0.0, 0
    B, H, W = p.shape
    for b in range(B):
        for i in range(H - 1):
            for j in range(W - 1):
                px = [(i, j), (i, j + 1), (i + 1, j)]
                if not all(valid[b][q] for q in px) or not any(obj[b][q] for q in px):
                    continue
                ix, iy = grey[b, i, j + 1] - grey[b, i, j], grey[b, i + 1, j] - grey[b, i, j]
                ex, ey = e[b, i, j + 1] - e[b, i, j], e[b, i + 1, j] - e[b, i, j]
                acc += np.exp(-sigma * np.hypot(ix, iy)) * (ex ** 2 + ey ** 2)
                cnt += 1
    return acc / cnt if cnt else 0.0


EDGE_VG = {
    "interior": jax.jit(jax.value_and_grad(
        lambda p, g, v, obj, img: L.edge_loss(p, g, v & obj, img))),
    "silhouette": jax.jit(jax.value_and_grad(
        lambda p, g, v, obj, img: L.edge_loss(p, g, v, img, obj_mask=obj))),
}


def test_edge_loss_supervises_the_silhouette_step():
    p, g, v, obj, img = _silhouette_case()
    vi, gi = EDGE_VG["interior"](p, g, v, obj, img)
    vs, gs = EDGE_VG["silhouette"](p, g, v, obj, img)
    gi, gs = np.asarray(gi), np.asarray(gs)
    # inside the object the gradients of pred and gt agree: the interior variant is blind
    assert float(vi) == 0.0 and np.all(gi == 0.0)
    # by hand: the 3x5 box (rows 3-5, cols 2-6) has 16 outline pairs (3 + 3 horizontal,
    # 5 + 5 vertical), each with a step error of 0.1 m (0.01 m^2) and each the forward pair
    # of exactly one site; the sites touching the box are its 15 own, 3 left of it and 5
    # above it: L = 16 * 0.01 / 23
    np.testing.assert_allclose(float(vs), 0.16 / 23, rtol=1e-5)
    np.testing.assert_allclose(float(vs), np_edge_sites(p, g, v, obj, img), rtol=1e-5)
    # gradient on both sides of the outline, none far from the object
    near = np.zeros_like(obj)
    near[:, 2:7, 1:8] = True                    # the box grown by one pixel
    assert np.abs(gs[obj]).max() > 0 and np.abs(gs[near & ~obj]).max() > 0
    assert np.all(gs[~near] == 0.0)
    # the right step (pred = gt) is the minimum: 0, zero gradient
    v0, g0 = EDGE_VG["silhouette"](g, g, v, obj, img)
    assert float(v0) == 0.0 and np.all(np.asarray(g0) == 0.0)


@jax.jit
def _edge_sites_parts(p, g, v, obj, img, K):
    """total_depth_loss's parts with the default and the interior edge sites, with the
    object mask and without: one program (op by op, ~120 compiles at this shape)."""
    interior = (L.DepthLossConfig(edge_sites="interior"),)
    return [L.total_depth_loss(p, g, v, o, img, K, *cfg)[1]
            for o in (obj, None) for cfg in ((), interior)]


def test_total_loss_edge_sites_switch():
    p, g, v, obj, img = _silhouette_case()
    K = np.array([[10.0, 0, 4.5], [0, 10.0, 4], [0, 0, 1]], np.float32)
    sil, inn, a, b = _edge_sites_parts(p, g, v, obj, img, K)   # sil: the default
    assert L.DepthLossConfig().edge_sites == "silhouette"
    np.testing.assert_allclose(float(sil["edge"]), np_edge_sites(p, g, v, obj, img), rtol=1e-5)
    assert float(inn["edge"]) == 0.0
    for k in ("ssi", "reg", "berhu", "scale", "norm"):     # nothing else changes
        assert float(sil[k]) == float(inn[k]), k
    # without an object mask the two variants are the same loss (stencil inside valid)
    assert float(a["edge"]) == float(b["edge"]) > 0.0


def test_silhouette_edge_ignores_invalid_depth_behind_the_object():
    # a hole in the wall's depth next to the box: those sites are dropped, and NaN/inf
    # there reaches neither the value nor the gradient
    p, g, v, obj, img = _silhouette_case()
    v = v.copy()
    v[:, 2:7, 7] = False                        # the column right of the box
    p_bad = p.copy()
    p_bad[:, 2:4, 7] = np.nan
    p_bad[:, 4:7, 7] = np.inf
    val, gr = EDGE_VG["silhouette"](p_bad, g, v, obj, img)
    gr = np.asarray(gr)
    assert np.isfinite(float(val)) and np.all(np.isfinite(gr)) and np.all(gr[~v] == 0.0)
    np.testing.assert_allclose(float(val), np_edge_sites(p, g, v, obj, img), rtol=1e-5)
