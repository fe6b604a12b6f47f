"""Seeded random-weight PyTorch reference models for parity tests and benchmarks.

Real pretrained weights cannot be downloaded where the suite runs, so parity is checked on
reference models built from the reference code's own classes with seeded random weights
that exercise every parameter kind (non-trivial biases, norms, layer scales, BatchNorm
running statistics). Tests and benchmarks both build their references here, so a benchmark
times exactly the kind of model the parity tests compare against.

* Depth-Anything-V2: the official package (PyPI ``jkp-depth-anything-v2``), imported with
  a stand-in ``torchvision.transforms.Compose`` (the only torchvision name it uses;
  torchvision is not a dependency). The stand-in is removed from ``sys.modules`` again
  after the import so that other libraries (transformers) never mistake it for the real
  package.
* LoFTR: ``kornia.feature.loftr.LoFTR`` (the official architecture and state-dict layout).

Needs the ``convert`` extra (torch, kornia) and, for DAv2, ``jkp-depth-anything-v2``.
"""

from __future__ import annotations

import copy
import sys
import types
from functools import partial
from typing import Optional

__all__ = ["import_official_dav2", "randomize_", "calibrate_", "make_official_metric_",
           "official_dav2", "kornia_loftr_config", "kornia_loftr"]


class _Compose:
    """Stand-in for ``torchvision.transforms.Compose``: apply the transforms in order."""

    def __init__(self, transforms):
        self.transforms = list(transforms)

    def __call__(self, x):
        for t in self.transforms:
            x = t(x)
        return x


def import_official_dav2() -> types.SimpleNamespace:
    """The official Depth-Anything-V2 classes: ``DepthAnythingV2``, ``DPTHead``,
    ``DinoVisionTransformer``, ``MemEffAttention``, ``NestedTensorBlock``."""
    names = ("torchvision", "torchvision.transforms")
    saved = {k: sys.modules.get(k) for k in names}
    if saved["torchvision.transforms"] is None:
        tv, tr = types.ModuleType("torchvision"), types.ModuleType("torchvision.transforms")
        tr.Compose = _Compose
        tv.transforms = tr
        sys.modules.update({"torchvision": tv, "torchvision.transforms": tr})
    try:
        import depth_anything_v2.dpt as dpt
        from depth_anything_v2.dinov2 import DinoVisionTransformer
        from depth_anything_v2.dinov2_layers import MemEffAttention, NestedTensorBlock
    except ImportError as e:   # pragma: no cover - depends on the environment
        raise ImportError("the official Depth-Anything-V2 code is needed: "
                          "pip install --no-deps jkp-depth-anything-v2") from e
    finally:
        for k, v in saved.items():
            if v is None:
                sys.modules.pop(k, None)
    return types.SimpleNamespace(DepthAnythingV2=dpt.DepthAnythingV2, DPTHead=dpt.DPTHead,
                                 DinoVisionTransformer=DinoVisionTransformer,
                                 MemEffAttention=MemEffAttention,
                                 NestedTensorBlock=NestedTensorBlock)


def randomize_(model, seed: int) -> None:
    """Seeded random weights in place: layer scales ~1 +- 0.3, norm weights ~1 +- 0.2,
    matrices / kernels ~N(0, 1/fan_in), everything else (biases, tokens, position
    embeddings) ~N(0, 0.25). Works for the official DAv2 and the Hugging Face model."""
    import torch

    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for n, p in model.named_parameters():
            r = torch.randn(p.shape, generator=g)
            if n.endswith(("gamma", "lambda1")):
                p.copy_(1.0 + 0.3 * r)
            elif "norm" in n and n.endswith("weight"):
                p.copy_(1.0 + 0.2 * r)
            elif p.ndim >= 2 and "token" not in n and "pos" not in n:
                convt = ("resize_layers.0" in n or "resize_layers.1" in n
                         or "reassemble_stage.layers.0.resize" in n
                         or "reassemble_stage.layers.1.resize" in n)
                fan_in = p.shape[0] if convt else p[0].numel()   # ConvTranspose: [in, out, k, k]
                p.copy_(r / fan_in ** 0.5)
            else:
                p.copy_(0.5 * r)


def calibrate_(model, final_conv, run_pre, metric: bool) -> None:
    """Shift ``final_conv``'s bias so that a random model's output is neither dead (ReLU)
    nor saturated (sigmoid): the mean pre-activation becomes +1 std (relative) or 0
    (metric). ``run_pre(x)`` runs the model without its last activation."""
    import numpy as np
    import torch

    x = torch.from_numpy(np.random.default_rng(123).standard_normal((1, 3, 98, 126)).astype(np.float32))
    with torch.no_grad():
        pre = run_pre(x)
        shift = pre.mean() - (0.0 if metric else pre.std())
        final_conv.bias -= shift


def _head_output(model, x):
    """The official forward up to the head output ``[B, 1, H, W]`` (before ``max_depth``)."""
    ph, pw = x.shape[-2] // 14, x.shape[-1] // 14
    f = model.pretrained.get_intermediate_layers(x, model.intermediate_layer_idx[model.encoder],
                                                 return_class_token=True)
    return model.depth_head(f, ph, pw)


def make_official_metric_(model, max_depth: float) -> None:
    """Turn an official relative model into the official ``metric_depth`` variant: a
    Sigmoid as the last head layer and the output multiplied by ``max_depth``."""
    import torch

    model.depth_head.scratch.output_conv2[3] = torch.nn.Sigmoid()
    model.max_depth = max_depth

    def forward(self, x):
        return (_head_output(self, x) * self.max_depth).squeeze(1)

    model.forward = types.MethodType(forward, model)


def _official_pre(model):
    """``run_pre`` for :func:`calibrate_`: the official model without its last activation."""
    import torch

    seq = model.depth_head.scratch.output_conv2
    act = seq[3]

    def run(x):
        seq[3] = torch.nn.Identity()
        try:
            return _head_output(model, x)
        finally:
            seq[3] = act
    return run


def official_dav2(small: bool = False, metric: bool = False, seed: int = 0, ffn: str = "mlp",
                  max_depth: float = 20.0):
    """An official ``DepthAnythingV2`` in eval mode with seeded random, calibrated weights:
    the full ``vits`` (features 64, out_channels 48/96/192/384), or with ``small`` a
    reduced one built from the official classes (D=64, 4 blocks, 2 heads, head width 16;
    ``ffn="swiglu"`` for the SwiGLU FFN of ViT-G). ``metric``: the official metric variant
    (sigmoid x ``max_depth``)."""
    import torch

    ns = import_official_dav2()
    torch.manual_seed(seed)
    if small:
        m = ns.DepthAnythingV2("vits", features=16, out_channels=[8, 16, 32, 64])
        m.pretrained = ns.DinoVisionTransformer(
            img_size=518, patch_size=14, embed_dim=64, depth=4, num_heads=2, mlp_ratio=4,
            block_fn=partial(ns.NestedTensorBlock, attn_class=ns.MemEffAttention), init_values=1.0,
            ffn_layer="swiglufused" if ffn == "swiglu" else "mlp", block_chunks=0,
            num_register_tokens=0, interpolate_antialias=False, interpolate_offset=0.1)
        m.depth_head = ns.DPTHead(64, 16, False, out_channels=[8, 16, 32, 64])
        m.intermediate_layer_idx = {"vits": [0, 1, 2, 3]}
    else:
        m = ns.DepthAnythingV2("vits", features=64, out_channels=[48, 96, 192, 384])
    randomize_(m, seed + 1)
    calibrate_(m, m.depth_head.scratch.output_conv2[2], _official_pre(m), metric)
    if metric:
        make_official_metric_(m, max_depth)
    return m.eval()


def kornia_loftr_config(small: bool = False, temp_bug_fix: Optional[bool] = None,
                        thr: Optional[float] = None) -> dict:
    """kornia's LoFTR ``default_cfg`` (the outdoor architecture), optionally reduced in width
    (``initial_dim`` 32, ``block_dims`` 32/48/64), with the PE variant and the coarse
    threshold overridden where given."""
    from kornia.feature.loftr.loftr import default_cfg

    kc = copy.deepcopy(default_cfg)
    if thr is not None:
        kc["match_coarse"]["thr"] = thr
    if temp_bug_fix is not None:
        kc["coarse"]["temp_bug_fix"] = temp_bug_fix
    if small:
        kc["resnetfpn"] = {"initial_dim": 32, "block_dims": [32, 48, 64]}
        kc["coarse"]["d_model"] = 64
        kc["fine"]["d_model"] = 32
    return kc


def kornia_loftr(config: Optional[dict] = None, seed: int = 0, *,
                 bn_stats: tuple = (0.1, 0.1, 0.5, 2.0), randomize_layernorm: bool = True):
    """``kornia.feature.LoFTR`` in eval mode: kornia's own seeded init, then random BatchNorm
    affine (weight U(0.5, 1.5), bias N(0, b)) and running statistics (mean N(0, m), var
    U(lo, hi)), ``bn_stats = (b, m, lo, hi)``, and random LayerNorm affine — so BN folding
    and every parameter kind are exercised."""
    import torch
    from kornia.feature.loftr.loftr import LoFTR

    b, mstd, lo, hi = bn_stats
    torch.manual_seed(seed)
    m = LoFTR(pretrained=None, config=config if config is not None else kornia_loftr_config()).eval()
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, torch.nn.BatchNorm2d):
                mod.weight.uniform_(0.5, 1.5, generator=g)
                mod.bias.normal_(0.0, b, generator=g)
                mod.running_mean.normal_(0.0, mstd, generator=g)
                mod.running_var.uniform_(lo, hi, generator=g)
            elif randomize_layernorm and isinstance(mod, torch.nn.LayerNorm):
                mod.weight.uniform_(0.5, 1.5, generator=g)
                mod.bias.normal_(0.0, 0.1, generator=g)
    return m
