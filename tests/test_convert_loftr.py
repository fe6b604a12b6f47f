"""LoFTR converter: official Lightning / kornia layouts, BN folding, transposes, the
temp_bug_fix sidecar, strict key checks."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
import torch

from kornia.feature.loftr.loftr import LoFTR as KLoFTR

from singref6d_jax.checkpoint import CheckpointFileError, CheckpointMismatchError
from singref6d_jax.convert.loftr import (convert_checkpoint, convert_state_dict, infer_temp_bug_fix,
                                         main, torch_layout)
from singref6d_jax.models.loftr import LoFTRConfig, init, load
from testing.configs import SMALL_LOFTR as SMALL
from testing.references import kornia_loftr, kornia_loftr_config

jax.config.update("jax_default_matmul_precision", "highest")

def small_kornia(seed=0):
    # wide BatchNorm statistics so that folding errors would show
    return kornia_loftr(kornia_loftr_config(small=True), seed, bn_stats=(0.2, 0.5, 0.2, 3.0))


@pytest.fixture(scope="module")
def full_sd():
    torch.manual_seed(0)
    return KLoFTR(pretrained=None).eval().state_dict()


def test_layout_matches_kornia_state_dict_and_our_tree(full_sd):
    """The expected key set is exactly kornia's (minus the weightless BN counters) and the
    converted tree is exactly what our model initialises."""
    cfg = LoFTRConfig()
    want = torch_layout(cfg)
    got = {k: tuple(v.shape) for k, v in full_sd.items() if not k.endswith("num_batches_tracked")}
    assert want == got
    params = convert_state_dict({k: v.numpy() for k, v in full_sd.items()}, cfg)
    ours = jax.tree_util.tree_map(lambda a: a.shape, params)
    ref = jax.tree_util.tree_map(lambda a: a.shape, init(jax.random.PRNGKey(0), cfg))
    assert ours == ref


@pytest.mark.parametrize("name,expected", [
    ("outdoor_ds.ckpt", False), ("indoor_ds.ckpt", False), ("indoor_ds_new.ckpt", True),
    ("loftr_outdoor.ckpt", False), ("loftr_indoor.ckpt", False), ("loftr_indoor_ds_new.ckpt", True),
    ("weights.pth", None)])
def test_infer_temp_bug_fix(name, expected):
    assert infer_temp_bug_fix(f"/some/dir/{name}") is expected


def test_cli_lightning_checkpoint_sidecar_and_override(tmp_path, full_sd):
    ckpt = {"state_dict": {f"matcher.{k}": v for k, v in full_sd.items()}, "epoch": 1, "global_step": 7}
    src = tmp_path / "indoor_ds_new.ckpt"
    torch.save(ckpt, src)
    out = tmp_path / "loftr_indoor_new.npz"
    assert main(["loftr", "--src", str(src), "--out", str(out)]) == 0
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["kind"] == "loftr" and meta["config"]["temp_bug_fix"] is True
    params, cfg = load(out)
    assert cfg.temp_bug_fix is True and cfg == LoFTRConfig(temp_bug_fix=True)
    # q_proj: Linear [out, in] -> kernel [in, out]
    np.testing.assert_array_equal(np.asarray(params["loftr_coarse"]["layers_3"]["q_proj"]["kernel"]),
                                  full_sd["loftr_coarse.layers.3.q_proj.weight"].numpy().T)
    np.testing.assert_array_equal(np.asarray(params["loftr_fine"]["layers_1"]["norm2"]["scale"]),
                                  full_sd["loftr_fine.layers.1.norm2.weight"].numpy())
    # the flag overrides the name
    out2 = tmp_path / "forced.npz"
    assert main(["--src", str(src), "--out", str(out2), "--no-temp-bug-fix"]) == 0
    assert load(out2)[1].temp_bug_fix is False
    # a bare kornia state dict (no prefix, no wrapper) with an uninformative name needs the flag
    bare = tmp_path / "weights.pth"
    torch.save(full_sd, bare)
    with pytest.raises(ValueError, match="--src.*temp-bug-fix"):
        main(["--src", str(bare), "--out", str(tmp_path / "x.npz")])
    assert main(["--src", str(bare), "--out", str(tmp_path / "y.npz"), "--temp-bug-fix"]) == 0
    p3, c3 = load(tmp_path / "y.npz")
    assert c3.temp_bug_fix is True
    for a, b in zip(jax.tree_util.tree_leaves(p3), jax.tree_util.tree_leaves(params)):
        assert np.array_equal(np.asarray(a), np.asarray(b))


def test_missing_unexpected_misshaped_keys_are_listed(full_sd):
    sd = {k: v.numpy() for k, v in full_sd.items()}
    cfg = LoFTRConfig()
    bad = dict(sd)
    del bad["backbone.layer2.0.downsample.1.running_var"]
    del bad["loftr_coarse.layers.7.mlp.2.weight"]
    bad["backbone.extra_head.weight"] = np.zeros((3,), np.float32)
    bad["fine_preprocess.down_proj.weight"] = np.zeros((128, 255), np.float32)
    with pytest.raises(CheckpointMismatchError) as e:
        convert_state_dict(bad, cfg)
    msg = str(e.value)
    for k in ("backbone.layer2.0.downsample.1.running_var", "loftr_coarse.layers.7.mlp.2.weight",
              "backbone.extra_head.weight", "fine_preprocess.down_proj.weight"):
        assert k in msg
    assert "missing" in msg and "unexpected" in msg and "mis-shaped" in msg
    # a checkpoint of another architecture is rejected, not silently cropped
    with pytest.raises(CheckpointMismatchError):
        convert_state_dict(sd, SMALL)


def test_batchnorm_folding_equals_torch_conv_bn():
    """Folded conv+BN (random running stats) of each kind of unit equals PyTorch eval-mode
    conv -> BN, run as our Flax backbone layers."""
    m = small_kornia(seed=3)
    params = convert_state_dict({k: v.numpy() for k, v in m.state_dict().items()}, SMALL)
    x = torch.rand(2, 1, 48, 64)
    with torch.no_grad():
        ref_stem = m.backbone.relu(m.backbone.bn1(m.backbone.conv1(x)))
        ref_block = m.backbone.layer2[0](m.backbone.layer1(ref_stem))   # strided, downsample BN
        ref = m.backbone(x)
    import flax.linen as nn
    from singref6d_jax.models.loftr.backbone import BasicBlock, ResNetFPN82

    # each layer jitted: one program per layer instead of an eager op (and its compile) per
    # convolution, bias and activation
    stem_fn = jax.jit(lambda p, x: nn.relu(nn.Conv(32, (7, 7), (2, 2), ((3, 3), (3, 3))).apply(
        {"params": p}, x)))
    xj = x.numpy().transpose(0, 2, 3, 1)
    bb = params["backbone"]
    stem = stem_fn(bb["conv1"], xj)
    np.testing.assert_allclose(np.asarray(stem), ref_stem.numpy().transpose(0, 2, 3, 1),
                               rtol=0, atol=2e-5 * float(ref_stem.abs().max()))
    h = stem
    block1 = jax.jit(BasicBlock(32, 1).apply)
    for name in ("layer1_0", "layer1_1"):
        h = block1({"params": bb[name]}, h)
    h = jax.jit(BasicBlock(48, 2).apply)({"params": bb["layer2_0"]}, h)
    np.testing.assert_allclose(np.asarray(h), ref_block.numpy().transpose(0, 2, 3, 1),
                               rtol=0, atol=2e-5 * float(ref_block.abs().max()))
    c, f = jax.jit(ResNetFPN82(32, (32, 48, 64)).apply)({"params": bb}, xj)
    for ours, theirs in ((c, ref[0]), (f, ref[1])):
        t = theirs.numpy().transpose(0, 2, 3, 1)
        assert np.abs(np.asarray(ours) - t).max() <= 1e-5 * np.abs(t).max()
    # without folding (running stats ignored) the result would be far off: the test has power
    unfolded = jax.tree_util.tree_map(lambda a: a, params)
    sd = m.state_dict()
    unfolded["backbone"]["conv1"]["kernel"] = sd["backbone.conv1.weight"].numpy().transpose(2, 3, 1, 0)
    stem_bad = stem_fn(unfolded["backbone"]["conv1"], xj)
    assert np.abs(np.asarray(stem_bad) - ref_stem.numpy().transpose(0, 2, 3, 1)).max() > 1e-2


def test_load_rejects_wrong_kind_and_tampered_arrays(tmp_path):
    m = small_kornia(seed=5)
    src = tmp_path / "loftr_outdoor.ckpt"
    torch.save({"state_dict": {f"matcher.{k}": v for k, v in m.state_dict().items()}}, src)
    npz, side, cfg = convert_checkpoint(src, tmp_path / "small.npz", cfg=SMALL)
    assert cfg.temp_bug_fix is False
    params, cfg2 = load(npz)
    assert cfg2 == cfg
    meta = json.loads(side.read_text())
    meta["kind"] = "dav2"
    side.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="kind"):
        load(npz)
    meta["kind"] = "loftr"
    small = dict(meta["config"])
    # sidecar no longer fits the arrays: the released widths (whose parameter shapes the tests
    # above have computed already, so that the check traces no other architecture)
    meta["config"].update(initial_dim=128, block_dims=[128, 196, 256])
    side.write_text(json.dumps(meta))
    with pytest.raises(CheckpointMismatchError):
        load(npz)
    meta["config"] = dict(small, not_a_field=1)
    side.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="not_a_field"):
        load(npz)
    # broken files name the file and what was being loaded (#16)
    meta["config"].pop("not_a_field")
    side.write_text(json.dumps(meta))
    assert load(npz)[1] == cfg
    good = npz.read_bytes()
    npz.write_bytes(good[: len(good) // 2])              # a truncated copy
    with pytest.raises(CheckpointFileError, match=r"LoFTR weights: weights file .*small\.npz.*"
                                                  r"expected a complete \.npz"):
        load(npz)
    npz.write_bytes(good)
    side.write_text(side.read_text()[:-5])               # a corrupt sidecar
    with pytest.raises(CheckpointFileError, match=r"LoFTR weights: config sidecar .*small\.json "
                                                  r"is not valid JSON"):
        load(npz)
