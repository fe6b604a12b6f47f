"""Mixed precision (``singref6d_jax.precision``): the policy, and the accuracy of the bf16
path measured against the peer's own loss -- our bf16 deviation from our float32 must stay
within 1.25x of what ``torch.autocast(dtype=torch.bfloat16)`` loses against PyTorch float32
on the same weights and inputs (official DAv2 and kornia LoFTR with seeded random weights,
through our converter, on real photographs)."""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from singref6d_jax import precision
from singref6d_jax.convert.depth import convert_file
from singref6d_jax.convert.loftr import convert_checkpoint
from singref6d_jax.models.loftr import load as load_loftr
from testing.configs import SMALL_LOFTR, TINY_DAV2
from testing.problems import pair_batch
from testing.references import kornia_loftr, kornia_loftr_config, official_dav2
from singref6d_jax.models import depth_anything as da
from singref6d_jax.models import singref_depth as sd
from singref6d_jax.models.loftr import loftr as lf

X86_AMX = "processor\t: 0\nflags\t\t: fpu sse2 avx512f avx512_bf16 amx_bf16 amx_tile\n"
X86_PLAIN = "processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512bw\n"
ARM_BF16 = "processor\t: 0\nFeatures\t: fp asimd sve bf16 i8mm\n"


# ----------------------------------------------------------------------------- the policy

def test_cpu_flag_parsing():
    assert precision.cpu_bf16_flags(X86_AMX) == ("amx_bf16", "avx512_bf16")
    assert precision.cpu_bf16_flags(X86_PLAIN) == ()
    assert precision.cpu_bf16_flags(ARM_BF16) == ("bf16",)
    assert precision.cpu_bf16_flags("") == ()


def test_resolve_and_errors():
    assert precision.resolve("float32") == "float32"
    assert precision.resolve("bfloat16") == "bfloat16"
    # auto follows the hardware of this machine: bf16 exactly when /proc/cpuinfo lists a
    # bf16 unit (this test runs on the CPU backend)
    assert jax.default_backend() == "cpu"
    expect = "bfloat16" if precision.cpu_bf16_flags() else "float32"
    assert precision.resolve("auto") == expect
    for bad in ("fp16", "bf16", None, 16):
        with pytest.raises(ValueError, match="precision: got"):
            precision.resolve(bad)
    with pytest.raises(ValueError, match="compute dtype"):
        precision.compute_dtype("auto")


@pytest.fixture(params=["round_operands", "bf16_result"])
def cpu_strategy(request, monkeypatch):
    """Both CPU forms of a bf16 product (this machine's and the other CPU kind's)."""
    monkeypatch.setattr(precision, "strategy", lambda: request.param)
    return request.param


def test_products_are_float32(cpu_strategy):
    """bf16 operands, float32 results; with rounded operands the accumulation is float32:
    a sum of 4096 products of exactly representable values is exact."""
    x = jnp.full((1, 4096), 1.0 + 2.0 ** -7, jnp.float32)      # exact in bf16
    w = jnp.ones((4096, 1), jnp.float32)
    y = jax.jit(lambda x, w: precision.dot(x, w, "bfloat16"))(x, w)
    e = jax.jit(lambda x, w: precision.einsum("ik,kj->ij", x, w, dtype="bfloat16"))(x, w)
    c = jax.jit(lambda x, w: precision.conv(x, w, (1, 1), ((0, 0), (0, 0)), "bfloat16"))(
        x.reshape(1, 1, 1, 4096), w.reshape(1, 1, 4096, 1))
    assert y.dtype == e.dtype == c.dtype == jnp.float32
    exact = 4096 * (1.0 + 2.0 ** -7)
    for v in (y, e, c):
        if cpu_strategy == "round_operands":
            assert float(v.ravel()[0]) == exact
        else:                                     # a bf16 result: within bf16 rounding
            assert abs(float(v.ravel()[0]) - exact) <= exact * 2.0 ** -8
    # operands are rounded to bf16 (1 + 2^-10 is not representable) ...
    z = jnp.full((1, 1), 1.0 + 2.0 ** -10, jnp.float32)
    assert float(precision.dot(z, jnp.ones((1, 1)), "bfloat16")[0, 0]) == 1.0
    # ... and not with float32
    assert float(precision.dot(z, jnp.ones((1, 1)), "float32")[0, 0]) == 1.0 + 2.0 ** -10


def test_this_machine_strategy():
    expect = "bf16_result" if precision.cpu_bf16_flags() else "round_operands"
    assert precision.strategy() == expect
    assert expect in precision.describe()


def test_pipeline_config_knob():
    from singref6d_jax.models.loftr import LoFTRConfig
    from singref6d_jax.pipeline import PipelineConfig
    dm = sd.SingRefDepthConfig()
    c = PipelineConfig(depth_model=dm, loftr=LoFTRConfig(), precision="bfloat16")
    assert c.depth_model.depth.dtype == "bfloat16" and c.loftr.compute_dtype == "bfloat16"
    c = PipelineConfig(depth_model=c.depth_model, loftr=c.loftr, precision="float32")
    assert c.depth_model.depth.dtype == "float32" and c.loftr.compute_dtype == "float32"
    auto = PipelineConfig(depth_model=dm, loftr=LoFTRConfig(), precision="auto")
    assert auto.loftr.compute_dtype == precision.resolve("auto")
    keep = PipelineConfig(depth_model=dm.replace(depth=dm.depth.replace(dtype="bfloat16")),
                          loftr=LoFTRConfig())
    assert keep.depth_model.depth.dtype == "bfloat16" and keep.loftr.compute_dtype == "float32"
    with pytest.raises(ValueError, match="precision: got 'half'"):
        PipelineConfig(depth="oracle", matcher="sift", precision="half")


# ----------------------------------------------------------------------------- DAv2

def _photo(hw, which="chelsea"):
    import cv2
    import skimage.data
    img = getattr(skimage.data, which)()
    return cv2.resize(img, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)


def _normalized(rgb):
    x = (rgb.astype(np.float32) / 255.0 - np.asarray(da.IMAGENET_MEAN, np.float32)) \
        / np.asarray(da.IMAGENET_STD, np.float32)
    return x[None]                                                   # [1, H, W, 3]


def _torch_f32_and_autocast(model, x):
    """The official model's output on NHWC ``x`` in float32 and under bf16 autocast."""
    xt = torch.from_numpy(np.asarray(x).transpose(0, 3, 1, 2).copy())
    with torch.inference_mode():
        t32 = model(xt).numpy()
        with torch.autocast("cpu", dtype=torch.bfloat16):
            tbf = model(xt).float().numpy()
    return t32, tbf


def _assert_within_autocast(obf, o32, tbf, t32, label):
    """Our bf16 deviation from our f32 (max and mean, relative) is at most 1.25x autocast's
    deviation from PyTorch f32."""
    t_max, t_mean = _devs(tbf, t32)
    o_max, o_mean = _devs(obf, o32)
    print(f"{label} bf16 deviation: torch autocast max {t_max:.2e} mean {t_mean:.2e}; "
          f"ours max {o_max:.2e} mean {o_mean:.2e}")
    assert 0 < o_max <= 1.25 * t_max
    assert 0 < o_mean <= 1.25 * t_mean


def _devs(a, ref):
    a, ref = np.asarray(a, np.float64), np.asarray(ref, np.float64)
    d = np.abs(a - ref)
    return float(d.max() / np.abs(ref).max()), float(d.mean() / np.abs(ref).mean())


@pytest.fixture(scope="module")
def dav2(tmp_path_factory):
    """Full ViT-S official metric DAv2 (x20), seeded random weights (layer scales ~1 +- 0.3:
    every block matters), converted by our converter."""
    tmp = tmp_path_factory.mktemp("dav2")
    m = official_dav2(small=False, metric=True, seed=3)
    src = tmp / "depth_anything_v2_metric_hypersim_vits.pth"
    torch.save(m.state_dict(), src)
    npz, _, _ = convert_file(src, tmp / "dav2.npz", max_depth=20.0)
    params, cfg = da.load(npz)
    return m, params, cfg


@pytest.fixture(scope="module")
def dav2_outputs(dav2):
    """The photo, both torch outputs and our float32 output, computed once for every
    CPU strategy (float32 does not depend on the strategy)."""
    m, params, cfg = dav2
    # 13 x 18 patches, non-square. Our bf16 deviation / autocast's (max, mean): 0.55-0.68 /
    # 0.58-0.73 here, 0.63-0.83 / 0.59-0.73 at 266 x 364 (19 x 26), where torch takes twice
    # as long
    x = _normalized(_photo((182, 252)))
    t32, tbf = _torch_f32_and_autocast(m, x)
    o32 = np.asarray(jax.jit(lambda p, x: da.apply(p, cfg, x))(params, jnp.asarray(x)))
    return x, t32, tbf, o32


def test_dav2_bf16_deviation_within_autocast(dav2, dav2_outputs, cpu_strategy):
    _, params, cfg = dav2
    x, t32, tbf, o32 = dav2_outputs
    bcfg = cfg.replace(dtype="bfloat16")
    obf = np.asarray(jax.jit(lambda p, x: da.apply(p, bcfg, x))(params, jnp.asarray(x)))
    assert obf.dtype == np.float32 and np.isfinite(obf).all()
    # our float32 is the reference's float32 (the parity the rest of the suite proves)
    assert _devs(o32, t32)[0] < 1e-4
    _assert_within_autocast(obf, o32, tbf, t32, f"DAv2 ({cpu_strategy})")


def test_scaled_depth_bf16_deviation_within_autocast(dav2, dav2_outputs):
    """SingRefDepth (DAv2 + four token scalers + dynamic scale) in bf16: trained-looking
    scalers (zero-init layers perturbed) add no more error than autocast loses on DAv2."""
    _, params, cfg = dav2
    dcfg = sd.SingRefDepthConfig(depth=cfg)
    p = sd.init(jax.random.key(0), dcfg, depth_params=params)
    # perturbed in NumPy: an eager jax.random draw or add per leaf shape compiles a program
    # each
    rng = np.random.default_rng(1)
    p["scaler"] = jax.tree_util.tree_map(
        lambda l: np.asarray(l) + np.float32(0.05) * rng.standard_normal(l.shape, np.float32),
        p["scaler"])
    x, t32, tbf, _ = dav2_outputs
    x = jnp.asarray(x)
    bcfg = dcfg.replace(depth=cfg.replace(dtype="bfloat16"))
    o32 = np.asarray(jax.jit(lambda p, x: sd.apply(p, dcfg, x))(p, x))
    obf = np.asarray(jax.jit(lambda p, x: sd.apply(p, bcfg, x))(p, x))
    # the perturbed scalers change the output (they are not the identity)
    assert _devs(o32, t32)[0] > 1e-3
    _assert_within_autocast(obf, o32, tbf, t32, "SingRefDepth (scalers perturbed)")


# ----------------------------------------------------------------------------- LoFTR

def _coarse_pairs_kornia(model, g0, g1):
    """kornia's coarse match set {(i, j)} (captured from its CoarseMatching data dict)."""
    cap = {}

    def hook(mod, args, out):
        cap.update({k: args[2][k] for k in ("b_ids", "i_ids", "j_ids")})

    h = model.coarse_matching.register_forward_hook(hook)
    try:
        model({"image0": g0, "image1": g1})
    finally:
        h.remove()
    return {(int(i), int(j)) for i, j in zip(cap["i_ids"], cap["j_ids"])}


def _coarse_pairs_ours(params, cfg, g0, g1):
    def coarse(p, a, b):
        # only the coarse slots leave the program: the fine stage after them is dead code,
        # neither lowered, compiled nor run
        d = lf.apply(p, cfg, a, b, diagnostics=True)[1]
        return d["i_ids"][0], d["j_ids"][0], d["coarse_valid"][0]

    i_ids, j_ids, v = (np.asarray(t) for t in jax.jit(coarse)(params, g0, g1))
    return {(int(i), int(j)) for i, j in zip(i_ids[v], j_ids[v])}


def _iou(a, b):
    return len(a & b) / max(len(a | b), 1)


@pytest.fixture(scope="module")
def loftr_pair(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("loftr")
    # the reduced-width outdoor architecture (testing.configs.SMALL_LOFTR): kornia under
    # bf16 autocast takes ~9 s on it (192 x 256, one thread) on a CPU without bf16 units,
    # minutes at full width
    km = kornia_loftr(kornia_loftr_config(small=True, thr=0.0), seed=0)
    src = tmp / "outdoor_ds.ckpt"
    torch.save({"state_dict": {f"matcher.{k}": v for k, v in km.state_dict().items()}}, src)
    convert_checkpoint(src, tmp / "loftr.npz", cfg=SMALL_LOFTR)
    params, cfg = load_loftr(tmp / "loftr.npz")
    # two framings of one photograph (a shift and a zoom), 192 x 256 gray: 15 coarse matches
    # in float32, autocast keeps 36 % of them (IoU), our bf16 87-100 % (256 x 320: 25
    # matches, 44 % / 88-92 %, autocast 60 % slower)
    import cv2
    import skimage.data
    img = cv2.cvtColor(skimage.data.astronaut(), cv2.COLOR_RGB2GRAY)
    a = cv2.resize(img[40:440, 20:520], (256, 192), interpolation=cv2.INTER_AREA)
    b = cv2.resize(img[70:430, 70:520], (256, 192), interpolation=cv2.INTER_AREA)
    return km, params, cfg, a, b


@pytest.fixture(scope="module")
def loftr_coarse(loftr_pair):
    """kornia's coarse match sets in float32 and under bf16 autocast, and ours in float32,
    computed once for every CPU strategy."""
    km, params, cfg, a, b = loftr_pair
    # no fine buckets: one fine-stage branch to trace instead of three (the coarse matches
    # are selected before the fine stage, so they are the same)
    cfg = dataclasses.replace(cfg, threshold=0.0, depth_fusion="none", fine_buckets=())
    ta = torch.from_numpy(a[None, None].astype(np.float32) / 255.0)
    tb = torch.from_numpy(b[None, None].astype(np.float32) / 255.0)
    with torch.inference_mode():
        k32 = _coarse_pairs_kornia(km, ta, tb)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            kbf = _coarse_pairs_kornia(km, ta, tb)
    ga, gb = jnp.asarray(a[None, ..., None]), jnp.asarray(b[None, ..., None])
    return cfg, ga, gb, k32, kbf, _coarse_pairs_ours(params, cfg, ga, gb)


def test_loftr_bf16_coarse_matches_within_autocast(loftr_pair, loftr_coarse, cpu_strategy):
    params = loftr_pair[1]
    cfg, ga, gb, k32, kbf, o32 = loftr_coarse
    obf = _coarse_pairs_ours(params, dataclasses.replace(cfg, compute_dtype="bfloat16"), ga, gb)
    assert len(k32) >= 10 and len(o32) >= 10            # a threshold where matches exist
    assert _iou(o32, k32) > 0.95                         # our float32 = kornia's float32
    k_iou, o_iou = _iou(kbf, k32), _iou(obf, o32)
    print(f"LoFTR coarse matches ({cpu_strategy}): kornia f32 {len(k32)} / autocast {len(kbf)} IoU {k_iou:.3f}; "
          f"ours f32 {len(o32)} / bf16 {len(obf)} IoU {o_iou:.3f}")
    assert o_iou >= k_iou


def test_pose_from_same_correspondences_unchanged():
    """The pose stage never sees the compute dtype: with the same depth and matches (oracle
    depth + SIFT: no learned part) the bf16 and float32 pipelines give bit-identical poses,
    statuses and confidences. (The dense check is on; its geometric hypotheses and local
    search, which read no config but their own, are off: two compiled programs of them cost
    half a minute here.)"""
    from singref6d_jax.data.synthetic import make_pair
    from singref6d_jax.pipeline import PipelineConfig, infer
    from testing.configs import FAST_VERIFY
    pairs = [make_pair("box", angle_deg=25, hw=(96, 128), distance=0.25, seed=s) for s in (0, 1)]
    batch = pair_batch(pairs, key=jax.random.key(0))
    outs = [infer(None, batch, PipelineConfig(depth="oracle", matcher="sift", crop_size=128,
                                              precision=pol, verify=FAST_VERIFY))
            for pol in ("float32", "bfloat16")]
    assert np.asarray(outs[0]["valid"]).all()
    for k in ("T_query", "T_q2r", "status", "confidence", "num_inliers"):
        np.testing.assert_array_equal(np.asarray(outs[0][k]), np.asarray(outs[1][k]), err_msg=k)


def test_fused_gpu_attention_equals_the_cpu_path(monkeypatch):
    """The GPU attention (one ``jax.nn.dot_product_attention`` call; XLA's implementation
    on this CPU) computes the same depth as the chunked CPU path, f32 and bf16."""
    from singref6d_jax.models import dinov2
    cfg = TINY_DAV2
    p = da.init(jax.random.key(0), cfg)
    x = np.random.default_rng(1).standard_normal((2, 56, 84, 3), np.float32)  # not an eager draw
    for dt in ("float32", "bfloat16"):
        c = cfg.replace(dtype=dt, attn_q_chunk=7)
        chunked = np.asarray(jax.jit(lambda p, x: da.apply(p, c, x))(p, x))
        monkeypatch.setattr(dinov2, "fused_attention", lambda: True)
        fused = np.asarray(jax.jit(lambda p, x: da.apply(p, c, x))(p, x))
        monkeypatch.setattr(dinov2, "fused_attention", lambda: False)
        tol = 1e-5 if dt == "float32" else 2e-2
        assert np.abs(fused - chunked).max() <= tol * np.abs(chunked).max(), dt


def test_cli_precision_flag():
    """``--precision`` on the pose / depth commands: auto by default, passed into the
    pipeline config; anything else is an argparse error naming the flag."""
    from singref6d_jax import cli
    ap = cli.build_parser()
    args = ap.parse_args(["pose", "--query", "q.png", "--ref", "r.png", "--camera", "cam.json"])
    assert args.precision == "auto"
    args.precision = "bfloat16"
    _, config = cli._pipeline(args)
    assert config.precision == "bfloat16"
    assert ap.parse_args(["depth", "x.png", "--precision", "float32"]).precision == "float32"
    with pytest.raises(SystemExit):
        ap.parse_args(["depth", "x.png", "--precision", "fp16"])


def test_training_model_precision(tmp_path):
    """``--model.precision`` sets the compute dtype of the trained depth model; the recorded
    architecture stays float32 and the bf16 depth is close to, not equal to, float32.
    (The model is the suite's tiny DAv2 encoder, given as converted ``--model.weights``: the
    knob does not depend on the encoder's size. Its fusion width is ViT-S's 64, so the
    scaler-init program is the one the scaled-depth test above compiled.)"""
    from singref6d_jax.checkpoint import save_npz
    from singref6d_jax.train import TrainConfig, build_model
    dcfg = TINY_DAV2.replace(features=64)
    npz, _ = save_npz(tmp_path / "tiny_dav2.npz", da.init(jax.random.key(1), dcfg),
                      dcfg.to_dict(), kind=da.CHECKPOINT_KIND)
    cfgs = {p: TrainConfig.create(**{"model.precision": p, "model.input_size": 56,
                                     "model.weights": str(npz)})
            for p in ("float32", "bfloat16")}
    assert cfgs["bfloat16"].model.precision == "bfloat16"
    with pytest.raises(ValueError, match="model.precision"):
        TrainConfig.create(**{"model.precision": "fp16"})
    rgb = np.random.default_rng(0).integers(0, 256, (1, 42, 56, 3), dtype=np.uint8)
    outs = {}
    for p, c in cfgs.items():
        spec = build_model(c, jax.random.key(0))
        assert spec.config["depth"]["dtype"] == "float32"
        assert spec.config["depth"]["embed_dim"] == dcfg.embed_dim
        outs[p] = np.asarray(jax.jit(spec.apply)(spec.params, rgb))
    d = np.abs(outs["bfloat16"] - outs["float32"]).max() / np.abs(outs["float32"]).max()
    assert 0 < d < 5e-2
