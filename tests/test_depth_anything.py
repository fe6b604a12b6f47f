"""Depth-Anything-V2 parity with the official PyTorch code and with Hugging Face, through our
converter; preprocessing + infer_image end to end; hooks; bad input; trace-once.

Reference models are seeded random inits (real weights cannot be downloaded here), built by
:mod:`testing.references` (which also imports the official package with a
stand-in for the one torchvision name it uses).
"""

from __future__ import annotations

from functools import partial

import numpy as np
import pytest

import jax
import flax.linen as nn
import torch

from singref6d_jax.checkpoint import (CheckpointFileError, CheckpointMismatchError, flatten_tree,
                                     save_npz)
from singref6d_jax.convert.depth import convert_file
from singref6d_jax.models import depth_anything as da
from testing.configs import TINY_DAV2
from testing.references import calibrate_, official_dav2, randomize_

jax.config.update("jax_default_matmul_precision", "highest")
TOL = 1e-5


def rel_err(a, ref):
    a, ref = np.asarray(a, np.float64), np.asarray(ref, np.float64)
    assert a.shape == ref.shape, (a.shape, ref.shape)
    return float(np.abs(a - ref).max() / np.abs(ref).max())


def convert_official(model, tmp_path, name: str, **options):
    src = tmp_path / name
    torch.save(model.state_dict(), src)
    npz, _, cfg = convert_file(src, tmp_path / (name + ".npz"), **options)
    params, cfg2 = da.load(npz)
    assert cfg2 == cfg
    return params, cfg


_apply = jax.jit(partial(da.apply, return_features=True), static_argnums=1)
# one small program instead of an eager op (and its compile) per step of the cubic resize
_preprocess = jax.jit(da.preprocess)


def _nhwc(x):
    return np.ascontiguousarray(x.transpose(0, 2, 3, 1))


def _check_official(model, params, cfg, shape, layers):
    x = np.random.default_rng(sum(shape)).standard_normal(shape).astype(np.float32)
    enc = model.pretrained
    captured = []

    def capture(*a, **k):  # record the encoder outputs of the same forward
        out = type(enc).get_intermediate_layers(enc, *a, **k)
        captured.append(out)
        return out

    enc.get_intermediate_layers = capture
    try:
        with torch.no_grad():
            ref = model(torch.from_numpy(x)).numpy()
    finally:
        del enc.get_intermediate_layers
    (feats,) = captured
    assert len(feats) == len(layers)
    depth, aux = _apply(params, cfg, _nhwc(x))
    assert (ref > 0).mean() > 0.3  # the random reference is not dead
    errs = {"depth": rel_err(depth, ref)}
    for i, ((tok, cls), (rtok, rcls)) in enumerate(zip(aux["encoder"], feats)):
        errs[f"tokens{i}"] = rel_err(tok, rtok.numpy())
        errs[f"cls{i}"] = rel_err(cls, rcls.numpy())
    print(shape, {k: f"{v:.2e}" for k, v in errs.items()})
    assert max(errs.values()) <= TOL, errs
    return depth, aux


# -------------------------------------------------------------------------- parity

def test_parity_official_vits_266x700_batch2(tmp_path):
    """Full ViT-S (relative) at a non-square 266x700, batch 2: a 19x50 patch grid, so the
    37x37 position grid is downsampled along one axis and upsampled along the other (the
    37-row axis itself, where the +0.1 offset and the scale-factor coordinate map still
    resample, is checked at 518 rows on the reduced models below)."""
    m = official_dav2(small=False, metric=False)
    params, cfg = convert_official(m, tmp_path, "depth_anything_v2_vits.pth")
    assert cfg == da.get_config("vits")
    _check_official(m, params, cfg, (2, 3, 266, 700), [2, 5, 8, 11])


@pytest.fixture(scope="module")
def official_reduced(tmp_path_factory):
    """``get(metric)``: the reduced official model (D=64, 4 blocks, 2 heads, head width 16) --
    relative with the MLP FFN, or metric (x20 m) with vitg's SwiGLU FFN -- and its
    conversion, built once for the parity and the end-to-end tests."""
    built = {}

    def get(metric):
        if metric not in built:
            m = official_dav2(small=True, metric=metric, ffn="swiglu" if metric else "mlp")
            name = ("depth_anything_v2_metric_hypersim_tiny.pth" if metric
                    else "depth_anything_v2_tiny.pth")
            built[metric] = (m, *convert_official(m, tmp_path_factory.mktemp("official"), name,
                                                  num_heads=2, layer_idx=[0, 1, 2, 3]))
        return built[metric]
    return get


@pytest.mark.parametrize("metric,ffn", [(False, "mlp"), (True, "swiglu")])
def test_parity_official_reduced(official_reduced, metric, ffn):
    """Reduced official model (D=64, 4 blocks, 2 heads, head width 16), batch 2: relative at
    182x252 (13x18 grid: bicubic downsampling of the 37x37 position grid) and 518x266
    (37x19: the 37-row axis is still resampled); metric (x20 m, with vitg's SwiGLU FFN) at
    518x266."""
    m, params, cfg = official_reduced(metric)
    assert cfg.metric == metric and cfg.max_depth == (20.0 if metric else 1.0) and cfg.ffn == ffn
    for shape in [(2, 3, 518, 266)] if metric else [(2, 3, 182, 252), (2, 3, 518, 266)]:
        _check_official(m, params, cfg, shape, [0, 1, 2, 3])


def _hf_model(metric: bool, seed: int = 0):
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    torch.manual_seed(seed)
    bb = Dinov2Config(hidden_size=64, num_hidden_layers=4, num_attention_heads=2, image_size=518,
                      patch_size=14, out_indices=[1, 2, 3, 4],
                      reshape_hidden_states=False, apply_layernorm=True)
    hc = DepthAnythingConfig(backbone_config=bb, reassemble_hidden_size=64, neck_hidden_sizes=[8, 16, 32, 64],
                             fusion_hidden_size=16, depth_estimation_type="metric" if metric else "relative",
                             max_depth=20 if metric else 1)
    m = DepthAnythingForDepthEstimation(hc).eval()
    randomize_(m, seed + 1)
    head = m.head
    act = head.activation2

    def run_pre(x):
        head.activation2 = torch.nn.Identity()
        md, head.max_depth = head.max_depth, 1
        try:
            return m(pixel_values=x).predicted_depth
        finally:
            head.activation2, head.max_depth = act, md

    calibrate_(m, head.conv3, run_pre, metric)
    return m


@pytest.mark.parametrize("metric", [False, True])
def test_parity_huggingface(tmp_path, metric):
    """Hugging Face DepthAnythingForDepthEstimation (small random config built from the HF
    config classes) through our converter, batch 2: relative from ``save_pretrained`` (hub
    names, .safetensors + config.json) at 518x266, metric (x20) from a raw ``state_dict``
    .bin (transformers-5 names) + config.json at 182x252. HF interpolates the position
    embeddings by size (no +0.1 offset): the converter selects ``pos_interp="size"``."""
    m = _hf_model(metric)
    d = tmp_path / "hf"
    if metric:
        d.mkdir()
        torch.save(m.state_dict(), d / "pytorch_model.bin")
        m.config.to_json_file(str(d / "config.json"))
        src = d / "pytorch_model.bin"
    else:
        m.save_pretrained(str(d))
        src = d / "model.safetensors"
    npz, _, cfg = convert_file(src, tmp_path / "hf.npz")
    params, cfg = da.load(npz)
    assert cfg.pos_interp == "size" and cfg.metric == metric and cfg.layer_idx == (0, 1, 2, 3)
    for shape in [(2, 3, 182, 252)] if metric else [(2, 3, 518, 266)]:
        x = np.random.default_rng(sum(shape)).standard_normal(shape).astype(np.float32)
        with torch.no_grad():
            ref = m(pixel_values=torch.from_numpy(x)).predicted_depth.numpy()
            fmaps = m.backbone(pixel_values=torch.from_numpy(x)).feature_maps
        depth, aux = _apply(params, cfg, _nhwc(x))
        assert (ref > 0).mean() > 0.3 and ref.std() > 1e-3 * np.abs(ref).max()
        errs = {"depth": rel_err(depth, ref)}
        for i, ((tok, cls), fm) in enumerate(zip(aux["encoder"], fmaps)):
            errs[f"tokens{i}"] = rel_err(tok, fm[:, 1:].numpy())
            errs[f"cls{i}"] = rel_err(cls, fm[:, 0].numpy())
        print("hf", metric, shape, {k: f"{v:.2e}" for k, v in errs.items()})
        assert max(errs.values()) <= TOL, errs


@pytest.mark.parametrize("metric", [False, True])
def test_predict_depth_matches_infer_image(official_reduced, metric):
    """End to end on a real photograph (skimage chelsea, 300x451 -> 518x784): our jitted
    preprocessing + forward + align-corners resize vs the official ``infer_image`` (which
    takes BGR and resizes with cv2.INTER_CUBIC), batch 2 (the image and its mirror), on the
    reduced official models of the parity test above."""
    import skimage.data

    m, params, cfg = official_reduced(metric)
    rgb = skimage.data.chelsea()
    batch = np.stack([rgb, rgb[:, ::-1]])
    # preprocessing alone (our cubic resize emulates cv2.INTER_CUBIC)
    ref_in, _ = m.image2tensor(np.ascontiguousarray(rgb[..., ::-1]), 518)
    ours_in = np.asarray(_preprocess(rgb)).transpose(0, 3, 1, 2)
    pre_err = float(np.abs(ours_in - ref_in.numpy()).max())
    out = np.asarray(da.predict_depth(params, cfg, batch))
    assert out.shape == (2, 300, 451) and out.dtype == np.float32
    errs = []
    for i in range(2):
        ref = m.infer_image(np.ascontiguousarray(batch[i][..., ::-1]), 518)
        errs.append(rel_err(out[i], ref))
    print(f"preprocess max|d|={pre_err:.2e}; predict_depth rel err {errs}")
    assert pre_err <= 1e-5
    assert max(errs) <= 1e-4


# ---------------------------------------------------------------------- small model API

# the input batch of the small-model tests (its forward, ``tiny_ref``, is computed once)
_X = np.random.default_rng(1).standard_normal((3, 56, 84, 3)).astype(np.float32)


@pytest.fixture(scope="module")
def tiny():
    # the relative (ReLU) head; whole-batch attention (attn_q_chunk=0), the reference of the
    # chunking test, so that the tests share its forward program
    cfg = TINY_DAV2.replace(metric=False, max_depth=1.0, attn_q_chunk=0)
    params = da.init(jax.random.PRNGKey(0), cfg)
    # push the random output away from the ReLU kink
    params["depth_head"]["scratch"]["output_conv2_2"]["bias"] = np.ones((1,), np.float32)
    return cfg, params


@pytest.fixture(scope="module")
def tiny_ref(tiny):
    """``_apply`` of the small model on ``_X`` (depth, features), as NumPy."""
    cfg, params = tiny
    return jax.tree_util.tree_map(np.asarray, _apply(params, cfg, _X))


def test_hook_in_parent_module_identity_and_addressable_features(tiny, tiny_ref):
    cfg, params = tiny
    calls = []

    class Scaled(nn.Module):
        cfg: da.DepthAnythingConfig

        def setup(self):
            self.dav2 = da.DepthAnythingV2(self.cfg)
            self.zero_convs = [nn.Conv(self.cfg.features, (1, 1), kernel_init=nn.initializers.zeros)
                               for _ in range(4)]

        def __call__(self, x):
            def hook(level, f):
                calls.append((level, f.shape))
                return f + self.zero_convs[level - 1](f)
            return self.dav2(x, hook=hook, return_features=True)

    shapes = jax.eval_shape(Scaled(cfg).init, jax.random.PRNGKey(2), _X)["params"]
    assert set(shapes) == {"dav2", "zero_convs_0", "zero_convs_1", "zero_convs_2", "zero_convs_3"}
    assert jax.tree_util.tree_structure(shapes["dav2"]) == jax.tree_util.tree_structure(params)
    pp = {k: {"kernel": np.zeros(v["kernel"].shape, np.float32), "bias": np.zeros(v["bias"].shape, np.float32)}
          for k, v in shapes.items() if k != "dav2"}  # the zero-init convs
    pp["dav2"] = params
    calls.clear()
    run = jax.jit(Scaled(cfg).apply)
    out, feats = run({"params": pp}, _X)
    base = tiny_ref[0]
    np.testing.assert_array_equal(np.asarray(out), base)
    h, w, C = 4, 6, cfg.features
    assert [c[0] for c in calls] == [4, 3, 2, 1]
    assert [c[1] for c in calls] == [(3, 2, 3, C), (3, h, w, C), (3, 2 * h, 2 * w, C), (3, 4 * h, 4 * w, C)]
    assert [f.shape for f in feats["F"]] == [(3, 16, 24, C), (3, 8, 12, C), (3, 4, 6, C), (3, 2, 3, C)]
    assert [f.shape for f in feats["F_fused"]] == [(3, 32, 48, C), (3, 16, 24, C), (3, 8, 12, C), (3, 4, 6, C)]
    assert feats["pre"].shape == (3, 56, 84)
    np.testing.assert_array_equal(np.maximum(np.asarray(feats["pre"]), 0), np.asarray(out))
    # the hook really feeds the fusion: a non-zero scaler changes the output (float32 arrays
    # as the zeros above, so that ``run`` is not traced and compiled again)
    pp["zero_convs_2"] = {"kernel": np.full((1, 1, C, C), 0.5, np.float32), "bias": np.zeros((C,), np.float32)}
    out2, _ = run({"params": pp}, _X)
    assert float(np.abs(np.asarray(out2) - base).max()) > 1e-3


def test_hook_must_keep_shape(tiny):
    cfg, params = tiny
    x = np.zeros((1, 28, 28, 3), np.float32)
    with pytest.raises(ValueError, match="hook"):
        jax.jit(partial(da.apply, hook=lambda level, f: f[:, :1]), static_argnums=1)(params, cfg, x)


def test_output_scale_multiplies_depth(tiny, tiny_ref):
    cfg, params = tiny
    base = tiny_ref[0]
    scale = np.array([2.0, 0.5, 3.0], np.float32)
    scaled = np.asarray(_apply(params, cfg, _X, output_scale=scale)[0])
    for i, s in enumerate(scale):
        np.testing.assert_allclose(scaled[i], s * base[i], rtol=1e-6)
    with pytest.raises(ValueError, match="output_scale"):
        _apply(params, cfg, _X, output_scale=np.ones((2,), np.float32))


def test_bf16_compute_deviation(tiny, tiny_ref):
    cfg, params = tiny
    f32 = tiny_ref[0]
    bf = np.asarray(_apply(params, cfg.replace(dtype="bfloat16"), _X)[0])
    assert bf.dtype == np.float32
    err = rel_err(bf, f32)
    print(f"bf16 vs f32 rel err {err:.2e}")
    assert 0 < err < 5e-2


@pytest.mark.parametrize("B,chunk", [(1, 5), (3, 7), (3, 2)])
def test_attention_chunking_equals_unchunked(tiny, tiny_ref, B, chunk):
    """Query-chunked attention (balanced chunks per image; unrolled for few steps, a loop
    for many) computes the same depth and encoder tokens as whole-batch attention (the
    first ``B`` images of the shared reference batch).
    56x84 -> 4x6 patches + class token = 25 tokens: chunk 5 -> 5 steps (unrolled), chunk 7 ->
    4 chunks of 7/7/7/4 rows x 3 images = 12 steps (unrolled), chunk 2 -> 13 x 3 = 39 steps
    (the loop, with padded rows)."""
    cfg, params = tiny
    assert cfg.attn_q_chunk == 0
    x = _X[:B]
    ref_d, ref_f = jax.tree_util.tree_map(lambda a: a[:B], tiny_ref)
    # one trace gives both the program that runs and the jaxpr inspected below
    traced = _apply.trace(params, cfg.replace(attn_q_chunk=chunk), x)
    d, f = traced.lower().compile()(params, x)
    # two float32 programs that sum the attention in another order: a few ulps per layer
    # (1.03e-6 seen on an AVX-512 host, under 1e-6 on AVX2 ones); a chunking error (a row
    # lost, a padded row counted) changes the tokens by far more
    tol = 5e-6
    assert rel_err(d, ref_d) <= tol
    for (t, c), (rt, rc) in zip(f["encoder"], ref_f["encoder"]):
        assert rel_err(t, rt) <= tol and rel_err(c, rc) <= tol
    # both code paths are covered: only the 39-step case runs as a loop
    assert ("scan" in str(traced.jaxpr)) == (B * -(-25 // chunk) > 32)


def test_predict_depth_traces_once_per_shape(tiny):
    cfg, params = tiny
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, (2, 40, 60, 3), dtype=np.uint8)
    traces = da._predict_jit._cache_size
    n0 = traces()
    a = da.predict_depth(params, cfg, img, input_size=28)
    b = da.predict_depth(params, cfg, rng.integers(0, 256, (2, 40, 60, 3), dtype=np.uint8), input_size=28)
    assert traces() == n0 + 1
    assert a.shape == b.shape == (2, 40, 60)
    a = np.asarray(a)
    assert np.isfinite(a).all()
    da.predict_depth(params, cfg, img[:1], input_size=28)
    assert traces() == n0 + 2
    single = da.predict_depth(params, cfg, img[0], input_size=28)
    assert single.shape == (40, 60)
    assert traces() == n0 + 2  # same [1, H, W, 3] program
    np.testing.assert_allclose(np.asarray(single), a[0], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("bad,match", [
    (np.zeros((40, 60), np.uint8), "shape"),
    (np.zeros((40, 60, 4), np.uint8), "shape"),
    (np.zeros((2, 1, 40, 60, 3), np.uint8), "shape"),
    (np.zeros((0, 60, 3), np.uint8), "empty"),
    (np.zeros((40, 60, 3), np.int32), "dtype"),
    (np.zeros((40, 60, 3), bool), "dtype"),
    ([[1, 2, 3]], "expected an array"),
])
def test_predict_depth_rejects_bad_input(tiny, bad, match):
    cfg, params = tiny
    with pytest.raises(ValueError, match=match) as e:
        da.predict_depth(params, cfg, bad)
    assert "rgb" in str(e.value)


def test_param_shapes_ignore_fields_that_shape_no_parameter(tiny):
    """``param_shapes`` (and so ``init`` and ``load``'s key check) looks shapes up per
    architecture: a config that differs from the small model in every field it ignores has
    exactly the parameters of its own abstract Flax init."""
    cfg, params = tiny
    other = cfg.replace(encoder="vits", dtype="bfloat16", attn_q_chunk=7, num_heads=4,
                        pos_interp="size", metric=True, max_depth=20.0, input_size=112)
    tree = jax.eval_shape(lambda k: da.DepthAnythingV2(other).init(k, np.zeros((1, 28, 28, 3))),
                          jax.random.PRNGKey(0))
    direct = {k: tuple(v.shape) for k, v in flatten_tree(tree["params"]).items()}
    assert da.param_shapes(other) == da.param_shapes(cfg) == direct
    assert {k: v.shape for k, v in flatten_tree(params).items()} == direct


def test_apply_rejects_bad_sizes(tiny):
    cfg, params = tiny
    with pytest.raises(ValueError, match="multiples of 14"):
        da.apply(params, cfg, np.zeros((1, 30, 28, 3), np.float32))
    with pytest.raises(ValueError, match=r"\[B, H, W, 3\]"):
        da.apply(params, cfg, np.zeros((28, 28, 3), np.float32))


def test_load_rejects_other_checkpoints(tmp_path, tiny):
    cfg, params = tiny
    save_npz(tmp_path / "loftr.npz", {"w": np.zeros(3)}, {"a": 1}, kind="loftr")
    with pytest.raises(ValueError, match="kind"):
        da.load(tmp_path / "loftr.npz")
    bad = jax.tree_util.tree_map(np.asarray, params)
    del bad["pretrained"]["blocks_1"]["ls2"]
    bad["pretrained"]["norm"]["scale"] = np.zeros(7, np.float32)
    save_npz(tmp_path / "bad.npz", bad, cfg.to_dict(), kind=da.CHECKPOINT_KIND)
    with pytest.raises(CheckpointMismatchError) as e:
        da.load(tmp_path / "bad.npz")
    assert "pretrained/blocks_1/ls2/gamma" in str(e.value) and "pretrained/norm/scale" in str(e.value)


def test_load_names_the_broken_file(tmp_path, tiny):
    """#16: a truncated .npz and a corrupt sidecar raise CheckpointFileError naming the file
    and what was being loaded (not zipfile.BadZipFile / json.JSONDecodeError)."""
    cfg, params = tiny
    npz, side = save_npz(tmp_path / "dav2.npz", params, cfg.to_dict(), kind=da.CHECKPOINT_KIND)
    assert da.load(npz)[1] == cfg
    good = npz.read_bytes()
    npz.write_bytes(good[:1000])
    with pytest.raises(CheckpointFileError) as e:
        da.load(npz)
    msg = str(e.value)
    assert msg.startswith("Depth-Anything-V2 weights: weights file ") and str(npz) in msg
    assert "1000 bytes" in msg and "expected a complete .npz" in msg
    npz.write_bytes(good)
    side.write_text("{not json")
    with pytest.raises(CheckpointFileError) as e:
        da.load(npz)
    assert str(side) in str(e.value) and "is not valid JSON" in str(e.value)
