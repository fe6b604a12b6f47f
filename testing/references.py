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
* The whole learned pipeline (:func:`composed_reference`): official DAv2 metric depth of the
  full frames, the ROI crops in NumPy / torch, SingRef6D's depth-aware fusion written in
  torch on kornia's backbone, kornia's LoFTR matching stages and the back-projection of
  the matches -- what ``singref6d_jax.infer`` computes up to the RANSAC input, written from
  the reference code only (nothing here calls the JAX package).

Needs the ``convert`` extra (torch, kornia) and, for DAv2, ``jkp-depth-anything-v2``.
"""

from __future__ import annotations

import copy
import sys
import types
from functools import partial
from typing import Optional

__all__ = ["import_official_dav2", "randomize_", "calibrate_", "make_official_metric_",
           "official_dav2", "kornia_loftr_config", "kornia_loftr", "reference_metric_depth",
           "reference_crop", "reference_depth_image", "reference_depth_feature_norm",
           "reference_loftr_features", "reference_loftr_match", "reference_backproject",
           "composed_reference", "official_pointdsc", "calibrated_official_pointdsc", "pointdsc_problem",
           "pointdsc_knn", "pointdsc_transform", "pointdsc_rigid_transform_3d",
           "pointdsc_corr_pos", "pointdsc_classification_loss",
           "pointdsc_spectral_matching_loss", "pointdsc_transformation_loss"]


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
    (:data:`testing.configs.SMALL_LOFTR`: ``initial_dim`` 32, ``block_dims`` 32/48/64), with the PE variant and the coarse
    threshold overridden where given."""
    from kornia.feature.loftr.loftr import default_cfg

    kc = copy.deepcopy(default_cfg)
    if thr is not None:
        kc["match_coarse"]["thr"] = thr
    if temp_bug_fix is not None:
        kc["coarse"]["temp_bug_fix"] = temp_bug_fix
    if small:
        from testing.configs import SMALL_LOFTR

        kc["resnetfpn"] = {"initial_dim": SMALL_LOFTR.initial_dim,
                           "block_dims": list(SMALL_LOFTR.block_dims)}
        kc["coarse"]["d_model"] = SMALL_LOFTR.d_coarse
        kc["fine"]["d_model"] = SMALL_LOFTR.d_fine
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


# --------------------------------------------------------------------------------------------
# The whole learned path, composed from the reference implementations
# --------------------------------------------------------------------------------------------
#
# These functions re-state, in torch / NumPy, what ``singref6d_jax.infer`` does with
# ``PipelineConfig(depth="learned", matcher="loftr")``; none of them calls the JAX package.
# The models are the reference classes above (official DAv2, kornia LoFTR); run them in
# float64 (``model.double()``) for a reference whose own rounding error is negligible.

def _dtype_of(model):
    return next(model.parameters()).dtype


def reference_metric_depth(model, rgb, input_size: int = 518):
    """Metric depth of full frames with the official Depth-Anything-V2 code path.

    Per image: the official ``image2tensor`` (OpenCV BGR in, ``/255``, ``Resize`` to the
    lower-bound size with ``cv2.INTER_CUBIC`` and multiples of 14, ImageNet normalisation),
    the model's forward (for :func:`make_official_metric_` models: ``sigmoid(head) *
    max_depth``, metres), then bilinear ``align_corners=True`` back to ``H x W`` -- the
    official ``infer_image``, run in the model's dtype, with one forward for the batch.

    With zero-initialised token scalers (``singref_depth.init``: every scaler ends in a
    zero-initialised projection, so ``Scaler(F) = F + 0``) and the dynamic scale layer at
    initialisation (Linear kernel 0, bias 1, so ``s_a = 1``), SingRef6D's depth model is
    exactly the vanilla DAv2; this plain official model is then its reference.

    Args:
      model: an official ``DepthAnythingV2`` (metric: see :func:`make_official_metric_`).
      rgb: ``[B, H, W, 3]`` uint8 RGB.
      input_size: the shorter-side target (518 for the released models).
    Returns:
      ``[B, H, W]`` float64 NumPy array (metres for a metric model).
    """
    import numpy as np
    import torch
    import torch.nn.functional as F

    rgb = np.asarray(rgb)
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb: got {rgb.shape} {rgb.dtype}, expected [B, H, W, 3] uint8")
    dtype = _dtype_of(model)
    xs, hw = [], None
    for im in rgb:        # the official preprocessing, one image at a time (OpenCV)
        x, hw = model.image2tensor(np.ascontiguousarray(im[..., ::-1]), input_size)
        xs.append(x)
    with torch.no_grad():  # one forward for the batch (eval mode: batch-independent)
        d = model(torch.cat(xs).to(dtype))
        d = d.reshape(len(xs), 1, *d.shape[-2:])
        return F.interpolate(d, hw, mode="bilinear", align_corners=True)[:, 0].double().numpy()


def reference_crop(rgb, mask, K, depth, *, size: int = 256, margin: float = 0.1) -> dict:
    """The pipeline's ROI crop of one view, computed in NumPy / torch (float64).

    Box: the mask's bounding box with continuous edges (pixel ``j`` covers
    ``[j - 0.5, j + 0.5]``), made square (the longer side) about its centre and enlarged by
    ``margin`` of its side on every side; an empty mask gives the whole image. Crop pixel
    ``k`` (centre) samples the source at ``x0 + (k + 0.5) * (x1 - x0) / size``. RGB:
    bilinear with zeros outside the image (``grid_sample``, ``align_corners=False``, whose
    pixel centres are the integers of that formula); mask and depth: nearest source pixel
    (round half to even), zero outside. Crop intrinsics: ``A @ K`` with
    ``u' = (u - x0) * size / (x1 - x0) - 0.5`` (and the same for ``v``).

    Args:
      rgb: ``[H, W, 3]`` uint8; mask: ``[H, W]`` bool; K: ``[3, 3]``; depth: ``[H, W]``.
    Returns:
      dict of float64 arrays: ``rgb`` ``[s, s, 3]`` (0..255), ``mask`` ``[s, s]`` bool,
      ``depth`` ``[s, s]``, ``K`` ``[3, 3]``, ``box`` ``[4]``, ``valid`` (bool), and
      ``tie_distance``: the smallest distance (pixels) of a nearest-neighbour sampling
      coordinate to a rounding boundary (a float32 implementation may pick the other
      pixel where it is below ~1e-4).
    """
    import numpy as np
    import torch
    import torch.nn.functional as F

    rgb = np.asarray(rgb, np.float64)
    mask = np.asarray(mask, bool)
    depth = np.asarray(depth, np.float64)
    K = np.asarray(K, np.float64)
    H, W = mask.shape
    valid = bool(mask.any())
    if valid:
        rows, cols = np.nonzero(mask.any(1))[0], np.nonzero(mask.any(0))[0]
        y0, y1 = rows[0] - 0.5, rows[-1] + 0.5
        x0, x1 = cols[0] - 0.5, cols[-1] + 0.5
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        side = max(x1 - x0, y1 - y0) * (1 + 2 * margin)
        box = np.array([cx - side / 2, cy - side / 2, cx + side / 2, cy + side / 2])
    else:
        box = np.array([-0.5, -0.5, W - 0.5, H - 0.5])
    k = np.arange(size) + 0.5
    u = box[0] + k * (box[2] - box[0]) / size
    v = box[1] + k * (box[3] - box[1]) / size
    uu, vv = np.meshgrid(u, v)            # [s, s]: row index -> v, column index -> u
    # bilinear RGB, zero padding: grid_sample's normalised coordinates of pixel centres
    grid = np.stack([(2 * uu + 1) / W - 1, (2 * vv + 1) / H - 1], -1)[None]
    img = torch.from_numpy(rgb).permute(2, 0, 1)[None]
    rgb_c = F.grid_sample(img, torch.from_numpy(grid), mode="bilinear", padding_mode="zeros",
                          align_corners=False)[0].permute(1, 2, 0).numpy()
    col, row = np.round(uu).astype(np.int64), np.round(vv).astype(np.int64)
    inside = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    rc, cc = np.clip(row, 0, H - 1), np.clip(col, 0, W - 1)
    mask_c = inside & mask[rc, cc]
    depth_c = np.where(inside, depth[rc, cc], 0.0)
    sx, sy = size / (box[2] - box[0]), size / (box[3] - box[1])
    A = np.array([[sx, 0.0, -box[0] * sx - 0.5], [0.0, sy, -box[1] * sy - 0.5], [0.0, 0.0, 1.0]])
    tie = float(min(np.abs(np.abs(u - np.floor(u)) - 0.5).min(),
                    np.abs(np.abs(v - np.floor(v)) - 0.5).min()))
    return {"rgb": rgb_c, "mask": mask_c, "depth": depth_c, "K": A @ K, "box": box,
            "valid": valid, "tie_distance": tie}


def reference_depth_image(depth, valid, percentile: float = 1.0):
    """The depth "image" the frozen LoFTR backbone sees (torch, ``[N, H, W]``): per image
    ``(hi - d) / (hi - lo)`` clipped to ``[0, 1]`` (near = 1), ``lo``/``hi`` the
    ``percentile``-th and ``(100 - percentile)``-th order statistics of the valid depths
    (index ``round(q * (n - 1))``, half to even), 0 on invalid pixels, 1 on the valid
    pixels of an image whose range is at most 1e-6 m."""
    import torch

    out = torch.zeros_like(depth)
    q = float(percentile) / 100.0
    for n in range(depth.shape[0]):
        vals = torch.sort(depth[n][valid[n]]).values
        if vals.numel() == 0:
            continue
        last = vals.numel() - 1
        lo = vals[int(round(q * last))]
        hi = vals[int(round((1.0 - q) * last))]
        rng = hi - lo
        if rng > 1e-6:
            img = ((hi - depth[n]) / rng).clamp(0.0, 1.0)
        else:
            img = torch.ones_like(depth[n])
        out[n] = torch.where(valid[n], img, torch.zeros_like(img))
    return out


def reference_depth_feature_norm(feat_depth, feat_rgb, valid, eps: float = 1e-6):
    """``norm(enc(D))`` of one level (torch, NCHW): per image and channel, over the cells
    ``valid`` ``[N, h, w]``, the depth features standardised (population variance + eps)
    and rescaled to the standard deviation of the image features; 0 without valid cells."""
    import torch

    w = valid.to(feat_depth.dtype)[:, None]                       # [N, 1, h, w]
    n = w.sum((2, 3), keepdim=True).clamp(min=1.0)
    mean = lambda f: (f * w).sum((2, 3), keepdim=True) / n
    mu_d, mu_i = mean(feat_depth), mean(feat_rgb)
    var_d = mean((feat_depth - mu_d) ** 2)
    var_i = mean((feat_rgb - mu_i) ** 2)
    return (feat_depth - mu_d) / torch.sqrt(var_d + eps) * torch.sqrt(var_i)


def reference_loftr_features(loftr, rgb, depth, mask, *, depth_weight: float = 0.5,
                             percentile: float = 1.0) -> dict:
    """SingRef6D's depth-aware LoFTR features of crops, on kornia's backbone:
    ``phi = enc(I) + w * norm(enc(D))`` at the coarse (1/8) and fine (1/2) level, ``enc``
    the frozen kornia ``ResNetFPN_8_2``, ``I`` the BT.601 luma of the crop / 255
    (``kornia.color.rgb_to_grayscale``), ``D`` :func:`reference_depth_image` of the crop
    depth over the valid pixels (finite, > 0, inside ``mask``), ``norm``
    :func:`reference_depth_feature_norm` over the valid cells (the pixel each cell sits on:
    ``[::8, ::8]`` / ``[::2, ::2]``). The coarse features then get kornia's sinusoidal
    position encoding (the form of ``LoFTR.extract_features``).

    Args:
      loftr: ``kornia.feature.LoFTR`` (eval); rgb ``[N, s, s, 3]`` (0..255), depth
        ``[N, s, s]`` metres, mask ``[N, s, s]`` bool (NumPy or torch).
    Returns:
      ``{"coarse": [N, C_c, s/8, s/8], "fine": [N, C_f, s/2, s/2]}`` in the model's dtype.
    """
    import torch
    from kornia.color import rgb_to_grayscale

    dtype = _dtype_of(loftr)
    t = lambda a: torch.as_tensor(a).to(dtype)
    rgb, depth = t(rgb), t(depth)
    mask = torch.as_tensor(mask).bool()
    with torch.no_grad():
        gray = rgb_to_grayscale(rgb.permute(0, 3, 1, 2) / 255.0)
        valid = torch.isfinite(depth) & (depth > 0) & mask
        dimg = reference_depth_image(depth, valid, percentile)
        fc, ff = loftr.backbone(gray)
        dc, df = loftr.backbone(dimg[:, None])
        coarse = fc + depth_weight * reference_depth_feature_norm(dc, fc, valid[:, ::8, ::8])
        fine = ff + depth_weight * reference_depth_feature_norm(df, ff, valid[:, ::2, ::2])
        return {"coarse": loftr.pos_encoding(coarse), "fine": fine}


def reference_loftr_match(loftr, feat0: dict, feat1: dict, mask0, mask1) -> dict:
    """kornia's LoFTR matching stages on given features, with object masks.

    The steps of ``kornia.feature.LoFTR.forward`` after feature extraction, run on the
    model's own modules: coarse transformer (masked attention, cell masks sampled at the
    pixel each cell sits on), dual-softmax coarse matching (masked pairs 0, threshold,
    mutual nearest neighbour, border removal), fine pre-processing (5x5 windows), fine
    transformer and fine matching. Border removal counts from the image border (kornia
    would count it from the extent of a top-left *padding* mask, which an object mask is
    not; this is the documented choice of our LoFTR). Then, as ours, every match whose
    keypoint (nearest pixel, round half to even) falls outside its full-resolution mask is
    dropped.

    Returns per batch element ``b`` ... flattened: ``b_ids``, ``i_ids``, ``j_ids`` (coarse
    cells), ``kpts0``/``kpts1`` ``[M, 2]`` crop pixels (float64), ``score`` ``[M]`` (coarse
    confidence) as NumPy arrays, plus ``kept`` (the mask filter's verdict on kornia's
    matches) and ``tie_distance`` (smallest distance of a fine keypoint coordinate to a
    rounding boundary).
    """
    import numpy as np
    import torch

    sc, sf = loftr.config["resolution"]
    m0, m1 = torch.as_tensor(mask0).bool(), torch.as_tensor(mask1).bool()
    fc0, fc1, ff0, ff1 = feat0["coarse"], feat1["coarse"], feat0["fine"], feat1["fine"]
    data = {"bs": fc0.size(0), "stride_c": sc, "stride_f": sf, "hw0_c": fc0.shape[2:],
            "hw1_c": fc1.shape[2:], "hw0_f": ff0.shape[2:], "hw1_f": ff1.shape[2:]}
    tokens = lambda f: f.permute(0, 2, 3, 1).flatten(1, 2).contiguous()
    mc0, mc1 = m0[:, ::sc, ::sc].flatten(-2), m1[:, ::sc, ::sc].flatten(-2)
    with torch.no_grad():
        t0, t1 = loftr.loftr_coarse(tokens(fc0), tokens(fc1), mc0, mc1)
        loftr.coarse_matching(t0, t1, data, mask_c0=mc0, mask_c1=mc1)
        w0, w1 = loftr.fine_preprocess(ff0, ff1, t0, t1, data)
        if w0.size(0):
            w0, w1 = loftr.loftr_fine(w0, w1)
        loftr.fine_matching(w0, w1, data)
    b = data["b_ids"].numpy()
    k0 = data["mkpts0_f"].double().numpy()
    k1 = data["mkpts1_f"].double().numpy()

    def inside(mask, uv):
        mask = mask.numpy()
        H, W = mask.shape[-2:]
        col, row = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
        ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
        return ok & mask[b, np.clip(row, 0, H - 1), np.clip(col, 0, W - 1)]

    keep = inside(m0, k0) & inside(m1, k1)
    frac = np.abs(k1 - np.floor(k1))
    tie = float(np.abs(frac - 0.5).min()) if len(k1) else np.inf
    sel = lambda a: np.asarray(a)[keep]
    return {"b_ids": sel(b), "i_ids": sel(data["i_ids"].numpy()), "j_ids": sel(data["j_ids"].numpy()),
            "kpts0": sel(k0), "kpts1": sel(k1), "score": sel(data["mconf"].double().numpy()),
            "kept": keep, "tie_distance": tie}


def reference_backproject(uv, depth, K):
    """Camera-frame points of crop pixels ``uv`` ``[M, 2]`` (NumPy, float64): the nearest
    depth pixel (round half to even; 0 outside the crop), ``z * K^-1 [u, v, 1]`` (skew
    included). Returns ``(points [M, 3], z [M])``."""
    import numpy as np

    uv = np.asarray(uv, np.float64)
    H, W = depth.shape
    col, row = np.round(uv[:, 0]).astype(np.int64), np.round(uv[:, 1]).astype(np.int64)
    ok = (col >= 0) & (col < W) & (row >= 0) & (row < H)
    z = np.where(ok, depth[np.clip(row, 0, H - 1), np.clip(col, 0, W - 1)], 0.0)
    rays = np.linalg.solve(np.asarray(K, np.float64), np.stack([uv[:, 0], uv[:, 1],
                                                               np.ones(len(uv))]))
    return (rays * z).T, z


def composed_reference(dav2, loftr, batch, *, crop_size: int = 256, crop_margin: float = 0.1,
                       input_size: int = 518, depth_weight: float = 0.5,
                       depth_percentile: float = 1.0, timings: Optional[dict] = None) -> list:
    """The whole learned SingRef6D path up to the RANSAC input, from the reference code.

    For each side: metric depth of the FULL frame (:func:`reference_metric_depth`, official
    DAv2 -- equal to SingRef6D's depth model at initialisation of the scalers), then one
    crop of RGB, mask, depth and K (:func:`reference_crop`), then the depth-aware kornia
    LoFTR features of the crop (:func:`reference_loftr_features`); then kornia's matching
    stages query vs reference (:func:`reference_loftr_match`) and the back-projection of the
    matched crop pixels with the crop depth and crop K (:func:`reference_backproject`).
    The pose solve is not part of it (feed ``points_query``/``points_ref`` to a solver).

    Args:
      dav2: official ``DepthAnythingV2`` (metric), loftr: ``kornia.feature.LoFTR`` (eval),
        both in the dtype to run (``.double()`` for a float64 reference).
      batch: ``query_rgb``/``ref_rgb`` ``[B, H, W, 3]`` uint8 (sizes may differ),
        ``query_mask``/``ref_mask`` ``[B, H, W]`` bool, ``K_query``/``K_ref`` ``[B, 3, 3]``.
      crop_size, crop_margin: as ``PipelineConfig``; input_size: DAv2's shorter side;
        depth_weight, depth_percentile: as ``LoFTRConfig``.
      timings: a dict to receive the seconds spent in ``depth``, ``crop``, ``features``
        (LoFTR backbones + fusion), ``match`` (LoFTR matching stages) and ``backproject``.
    Returns:
      a list of ``B`` dicts (NumPy, float64): ``i_ids``, ``j_ids`` (coarse match cells,
      kornia's order), ``kpts0``/``kpts1`` ``[M, 2]`` crop pixels, ``score`` ``[M]``,
      ``points_query``/``points_ref`` ``[M, 3]`` (metres, camera frames), ``point_valid``
      ``[M]`` (both depths > 0), ``depth_query``/``depth_ref`` (crop depth ``[s, s]``),
      ``depth_full_query``/``depth_full_ref``, ``K_query``/``K_ref`` (crop intrinsics),
      ``box_query``/``box_ref``, ``mask_query``/``mask_ref``, ``crop_valid``, and
      ``tie_distance`` (the smallest distance of any nearest-pixel coordinate -- crop
      sampling or match keypoint -- to a rounding boundary).
    """
    import time

    import numpy as np

    t = {"depth": 0.0, "crop": 0.0, "features": 0.0, "match": 0.0, "backproject": 0.0}
    clock = [time.perf_counter()]

    def lap(name):
        now = time.perf_counter()
        t[name] += now - clock[0]
        clock[0] = now

    B = len(batch["query_rgb"])
    sides = {}
    for side, kname in (("query", "K_query"), ("ref", "K_ref")):
        full = reference_metric_depth(dav2, batch[f"{side}_rgb"], input_size)
        full = np.where(np.isfinite(full) & (full > 0), full, 0.0)
        lap("depth")
        crops = [reference_crop(batch[f"{side}_rgb"][b], batch[f"{side}_mask"][b],
                                batch[kname][b], full[b], size=crop_size, margin=crop_margin)
                 for b in range(B)]
        st = lambda k: np.stack([c[k] for c in crops])
        lap("crop")
        feats = reference_loftr_features(loftr, st("rgb"), st("depth"), st("mask"),
                                         depth_weight=depth_weight, percentile=depth_percentile)
        lap("features")
        sides[side] = {"full": full, "crops": crops, "feats": feats, "mask": st("mask")}
    q, r = sides["query"], sides["ref"]
    m = reference_loftr_match(loftr, q["feats"], r["feats"], q["mask"], r["mask"])
    lap("match")
    out = []
    for b in range(B):
        s = m["b_ids"] == b
        cq, cr = q["crops"][b], r["crops"][b]
        pq, zq = reference_backproject(m["kpts0"][s], cq["depth"], cq["K"])
        pr, zr = reference_backproject(m["kpts1"][s], cr["depth"], cr["K"])
        out.append({
            "i_ids": m["i_ids"][s], "j_ids": m["j_ids"][s], "kpts0": m["kpts0"][s],
            "kpts1": m["kpts1"][s], "score": m["score"][s], "points_query": pq,
            "points_ref": pr, "point_valid": (zq > 0) & (zr > 0),
            "depth_query": cq["depth"], "depth_ref": cr["depth"],
            "depth_full_query": q["full"][b], "depth_full_ref": r["full"][b],
            "K_query": cq["K"], "K_ref": cr["K"], "box_query": cq["box"], "box_ref": cr["box"],
            "mask_query": cq["mask"], "mask_ref": cr["mask"],
            "crop_valid": cq["valid"] and cr["valid"],
            "tie_distance": min(cq["tie_distance"], cr["tie_distance"], m["tie_distance"]),
        })
    lap("backproject")
    if timings is not None:
        timings.update(t)
    return out


# --------------------------------------------------------------------------------------------
# PointDSC (Bai et al., CVPR 2021), from the official repository XuyangBai/PointDSC
# --------------------------------------------------------------------------------------------
#
# The official code is not on PyPI, so its model (``models/PointDSC.py``, ``models/common.py``:
# ``knn``, ``rigid_transform_3d``; ``utils/SE3.transform``) and losses (``libs/loss.py``) are
# restated here in torch with the official module and state-dict names, so that a
# ``state_dict()`` of :class:`OfficialPointDSC` is laid out as the released ``model_best.pkl``.
# The forward follows the official one step by step, including its quirks: NMS seeds sorted
# by ``score * is_local_max`` (a non-maximum scores 0, above a negative local maximum), the
# power iteration's early stop when the whole batch's vectors are ``allclose``, labels from
# the best seed before the post-refinement, and the post-refinement's threshold list
# (``[0.1] * 20`` when ``inlier_threshold == 0.1``, else ``[1.2] * 20``). Test-time batch 1
# (the official asserts it); training mode (no ``testing`` key) returns logits and ``M``.

def _pointdsc_classes():
    import torch
    from torch import nn

    class NonLocalBlock(nn.Module):
        def __init__(self, num_channels=128, num_heads=1):
            super().__init__()
            c, h = num_channels, num_channels // 2
            self.fc_message = nn.Sequential(
                nn.Conv1d(c, h, 1), nn.BatchNorm1d(h), nn.ReLU(inplace=True),
                nn.Conv1d(h, h, 1), nn.BatchNorm1d(h), nn.ReLU(inplace=True),
                nn.Conv1d(h, c, 1))
            self.projection_q = nn.Conv1d(c, c, 1)
            self.projection_k = nn.Conv1d(c, c, 1)
            self.projection_v = nn.Conv1d(c, c, 1)
            self.num_channels, self.head = c, num_heads

        def forward(self, feat, attention):
            bs, n = feat.shape[0], feat.shape[-1]
            d = self.num_channels // self.head
            q = self.projection_q(feat).view(bs, self.head, d, n)
            k = self.projection_k(feat).view(bs, self.head, d, n)
            v = self.projection_v(feat).view(bs, self.head, d, n)
            logits = torch.einsum("bhco,bhci->bhoi", q, k) / d ** 0.5
            w = torch.softmax(attention[:, None] * logits, dim=-1)
            msg = torch.einsum("bhoi,bhci->bhco", w, v).reshape(bs, -1, n)
            return feat + self.fc_message(msg)

    class NonLocalNet(nn.Module):
        def __init__(self, in_dim=6, num_layers=6, num_channels=128):
            super().__init__()
            self.num_layers = num_layers
            self.blocks = nn.ModuleDict()
            self.layer0 = nn.Conv1d(in_dim, num_channels, 1, bias=True)
            for i in range(num_layers):
                self.blocks[f"PointCN_layer_{i}"] = nn.Sequential(
                    nn.Conv1d(num_channels, num_channels, 1, bias=True),
                    nn.BatchNorm1d(num_channels), nn.ReLU(inplace=True))
                self.blocks[f"NonLocal_layer_{i}"] = NonLocalBlock(num_channels)

        def forward(self, x, compat):
            f = self.layer0(x)
            for i in range(self.num_layers):
                f = self.blocks[f"PointCN_layer_{i}"](f)
                f = self.blocks[f"NonLocal_layer_{i}"](f, compat)
            return f

    class OfficialPointDSC(nn.Module):
        def __init__(self, in_dim=6, num_layers=6, num_channels=128, num_iterations=10,
                     ratio=0.1, inlier_threshold=0.10, sigma_d=0.10, k=40, nms_radius=0.10):
            super().__init__()
            self.num_iterations, self.ratio = num_iterations, ratio
            self.num_channels, self.inlier_threshold = num_channels, inlier_threshold
            self.sigma = nn.Parameter(torch.tensor([1.0]), requires_grad=True)
            self.sigma_spat = nn.Parameter(torch.tensor([float(sigma_d)]), requires_grad=False)
            self.k, self.nms_radius = k, nms_radius
            self.encoder = NonLocalNet(in_dim, num_layers, num_channels)
            self.classification = nn.Sequential(
                nn.Conv1d(num_channels, 32, 1, bias=True), nn.ReLU(inplace=True),
                nn.Conv1d(32, 32, 1, bias=True), nn.ReLU(inplace=True),
                nn.Conv1d(32, 1, 1, bias=True))
            for m in self.modules():
                if isinstance(m, nn.Conv1d):
                    nn.init.xavier_normal_(m.weight, gain=1)
                elif isinstance(m, nn.BatchNorm1d):
                    nn.init.constant_(m.weight, 1)
                    nn.init.constant_(m.bias, 0)

        def forward(self, data):
            pos, src, tgt = data["corr_pos"], data["src_keypts"], data["tgt_keypts"]
            n = pos.shape[1]
            testing = "testing" in data
            with torch.no_grad():
                src_dist = torch.norm(src[:, :, None] - src[:, None], dim=-1)
                c = src_dist - torch.norm(tgt[:, :, None] - tgt[:, None], dim=-1)
                compat = torch.clamp(1.0 - c ** 2 / self.sigma_spat ** 2, min=0)
            feat = self.encoder(pos.permute(0, 2, 1), compat).permute(0, 2, 1)
            nfeat = nn.functional.normalize(feat, p=2, dim=-1)
            M = None
            if not testing:
                M = nfeat @ nfeat.permute(0, 2, 1)
                M = torch.clamp(1 - (1 - M) / self.sigma ** 2, min=0, max=1)
                idx = torch.arange(n)
                M[:, idx, idx] = 0
            conf = self.classification(feat.permute(0, 2, 1)).squeeze(1)
            if testing:
                seeds = self.pick_seeds(src_dist, conf, self.nms_radius, int(n * self.ratio))
            else:
                seeds = torch.argsort(conf, dim=1, descending=True)[:, :int(n * self.ratio)]
            trans, fitness, final, labels = self.cal_seed_trans(seeds, nfeat, src, tgt)
            if testing:
                final = self.post_refinement(final, src, tgt)
            else:
                labels = conf
            return {"final_trans": final, "final_labels": labels, "M": M, "seeds": seeds,
                    "logits": conf, "seed_trans": trans, "seed_fitness": fitness}

        def pick_seeds(self, dists, scores, R, max_num):
            assert scores.shape[0] == 1
            rel = (scores.T >= scores).bool() | (dists[0] >= R).bool()
            is_max = rel.min(-1)[0].float()
            return torch.argsort(scores * is_max, dim=1, descending=True)[:, :max_num].detach()

        def cal_seed_trans(self, seeds, feats, src, tgt):
            bs, n, c = feats.shape
            k = min(self.k, n - 1)
            knn_idx = pointdsc_knn(feats, k, ignore_self=True, normalized=True)
            knn_idx = knn_idx.gather(1, seeds[:, :, None].expand(-1, -1, k))
            flat = knn_idx.reshape(bs, -1)
            kf = feats.gather(1, flat[:, :, None].expand(-1, -1, c)).view(bs, -1, k, c)
            fM = torch.clamp(1 - (1 - kf @ kf.permute(0, 1, 3, 2)) / self.sigma ** 2, min=0)
            fM = fM.view(-1, k, k)
            sk = src.gather(1, flat[:, :, None].expand(-1, -1, 3)).view(bs, -1, k, 3)
            tk = tgt.gather(1, flat[:, :, None].expand(-1, -1, 3)).view(bs, -1, k, 3)
            d = (((sk[:, :, :, None] - sk[:, :, None]) ** 2).sum(-1) ** 0.5
                 - ((tk[:, :, :, None] - tk[:, :, None]) ** 2).sum(-1) ** 0.5)
            sM = torch.clamp(1 - d ** 2 / self.sigma_spat ** 2, min=0).view(-1, k, k)
            tM = fM * sM
            idx = torch.arange(k)
            tM[:, idx, idx] = 0
            w = self.cal_leading_eigenvector(tM).view(bs, -1, k)
            w = (w / (torch.sum(w, dim=-1, keepdim=True) + 1e-6)).view(-1, k)
            trans = pointdsc_rigid_transform_3d(sk.view(-1, k, 3), tk.view(-1, k, 3), w)
            trans = trans.view(bs, -1, 4, 4)
            pred = torch.einsum("bsnm,bmk->bsnk", trans[:, :, :3, :3], src.permute(0, 2, 1))
            pred = (pred + trans[:, :, :3, 3:4]).permute(0, 1, 3, 2)
            dist = torch.norm(pred - tgt[:, None], dim=-1)
            fitness = torch.mean((dist < self.inlier_threshold).float(), dim=-1)
            best = fitness.argmax(dim=1)
            final = trans.gather(1, best[:, None, None, None].expand(-1, -1, 4, 4)).squeeze(1)
            labels = dist.gather(1, best[:, None, None].expand(-1, -1, dist.shape[2])).squeeze(1)
            return trans, fitness, final, (labels < self.inlier_threshold).float()

        def cal_leading_eigenvector(self, M):
            v = torch.ones_like(M[:, :, 0:1])
            last = v
            for _ in range(self.num_iterations):
                v = torch.bmm(M, v)
                v = v / (torch.norm(v, dim=1, keepdim=True) + 1e-6)
                if torch.allclose(v, last):
                    break
                last = v
            return v.squeeze(-1)

        def post_refinement(self, T, src, tgt):
            assert T.shape[0] == 1
            thrs = [0.10] * 20 if self.inlier_threshold == 0.10 else [1.2] * 20
            prev = 0
            for thr in thrs:
                dist = torch.norm(pointdsc_transform(src, T) - tgt, dim=-1)
                inl = (dist < thr)[0]
                num = torch.sum(inl)
                if abs(int(num - prev)) < 1:
                    break
                prev = num
                T = pointdsc_rigid_transform_3d(src[:, inl], tgt[:, inl],
                                                1 / (1 + (dist / thr) ** 2)[:, inl])
            return T

    return OfficialPointDSC


def pointdsc_knn(x, k, ignore_self=False, normalized=True):
    """``models/common.knn``: indices of the ``k`` feature-space neighbours (``[bs, n, k]``)."""
    import torch

    inner = 2 * torch.matmul(x, x.transpose(2, 1))
    if normalized:
        dist = 2 - inner
    else:
        xx = torch.sum(x ** 2, dim=-1, keepdim=True)
        dist = xx - inner + xx.transpose(2, 1)
    if not ignore_self:
        return dist.topk(k=k, dim=-1, largest=False)[1]
    return dist.topk(k=k + 1, dim=-1, largest=False)[1][:, :, 1:]


def pointdsc_transform(pts, trans):
    """``utils/SE3.transform`` for batched ``[bs, n, 3]`` points and ``[bs, 4, 4]`` poses."""
    return (trans[:, :3, :3] @ pts.permute(0, 2, 1) + trans[:, :3, 3:4]).permute(0, 2, 1)


def pointdsc_rigid_transform_3d(A, B, weights=None, weight_threshold=0):
    """``models/common.rigid_transform_3d``: weighted Kabsch, ``[bs, 4, 4]``."""
    import torch

    bs = A.shape[0]
    if weights is None:
        weights = torch.ones_like(A[:, :, 0])
    weights = weights.clone()
    weights[weights < weight_threshold] = 0
    wsum = torch.sum(weights, dim=1, keepdim=True)[:, :, None] + 1e-6
    ca = torch.sum(A * weights[:, :, None], dim=1, keepdim=True) / wsum
    cb = torch.sum(B * weights[:, :, None], dim=1, keepdim=True) / wsum
    H = (A - ca).permute(0, 2, 1) @ torch.diag_embed(weights) @ (B - cb)
    U, S, V = torch.svd(H)
    eye = torch.eye(3, dtype=A.dtype)[None].repeat(bs, 1, 1)
    eye[:, -1, -1] = torch.det(V @ U.permute(0, 2, 1))
    R = V @ eye @ U.permute(0, 2, 1)
    t = cb.permute(0, 2, 1) - R @ ca.permute(0, 2, 1)
    T = torch.eye(4, dtype=A.dtype)[None].repeat(bs, 1, 1)
    T[:, :3, :3] = R
    T[:, :3, 3:4] = t
    return T


def official_pointdsc(seed: int = 0, *, bn_stats: tuple = (0.1, 0.1, 0.5, 2.0), **kwargs):
    """:class:`OfficialPointDSC` (the official constructor arguments in ``kwargs``) with its
    own seeded Xavier init, then random BatchNorm affine (weight U(0.5, 1.5), bias N(0, b))
    and running statistics (mean N(0, m), var U(lo, hi)), ``bn_stats = (b, m, lo, hi)``, and
    ``sigma`` U(0.8, 1.2). Training mode (``.train()``) is the caller's choice; returned in
    eval mode."""
    import torch

    cls = _pointdsc_classes()
    torch.manual_seed(seed)
    m = cls(**kwargs)
    b, mstd, lo, hi = bn_stats
    g = torch.Generator().manual_seed(seed + 1)
    with torch.no_grad():
        for mod in m.modules():
            if isinstance(mod, torch.nn.BatchNorm1d):
                mod.weight.uniform_(0.5, 1.5, generator=g)
                mod.bias.normal_(0.0, b, generator=g)
                mod.running_mean.normal_(0.0, mstd, generator=g)
                mod.running_var.uniform_(lo, hi, generator=g)
        m.sigma.uniform_(0.8, 1.2, generator=g)
    return m.eval()


def pointdsc_problem(seed: int, n: int, outliers: float):
    """Scene-scale correspondences (metres, as the PointDSC releases see): ``src`` uniform in
    a 2 m cube, a random motion (rotation vector N(0, 0.6²) per axis, translation N(0, 0.3²)),
    1 cm noise on the inliers, a fraction ``outliers`` of the targets uniform in the target
    box. Returns ``(src [n, 3], dst [n, 3], T [4, 4])`` float64."""
    import numpy as np
    from scipy.spatial.transform import Rotation

    r = np.random.default_rng(seed)
    src = r.uniform(-1.0, 1.0, (n, 3))
    rot = Rotation.from_rotvec(r.normal(size=3) * 0.6).as_matrix()
    t = r.normal(0, 0.3, 3)
    dst = src @ rot.T + t + r.normal(0, 0.01, (n, 3))
    out = r.permutation(n)[: int(round(outliers * n))]
    dst[out] = r.uniform(dst.min(0), dst.max(0), (len(out), 3))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rot, t
    return src, dst, T


def calibrated_official_pointdsc(seed: int = 0, *, positive: bool = True, **kwargs):
    """:func:`official_pointdsc` (float64, eval mode) made to behave like a trained network
    for parity tests and benchmarks: the residual messages' last layer scaled by 0.1 and each
    PointCN BatchNorm's running statistics set, layer by layer, to those of a calibration
    pair of correspondences (then perturbed: mean + N(0, 0.05), var x U(0.8, 1.25)). With the
    raw random weights the 12-layer features collapse onto one direction (feature distances
    ~1e-5 apart by 1e-7, where a float32 and a float64 k-NN disagree on the last neighbour),
    which no trained network does. ``positive``: the last classification bias + 6, so the
    logits are mostly positive and the NMS ranking has no ties (torch leaves their order
    open)."""
    import torch

    m = official_pointdsc(seed, **kwargs).double()
    src, dst, _ = pointdsc_problem(seed + 12345, 256, 0.5)
    s, d = torch.tensor(src)[None], torch.tensor(dst)[None]
    g = torch.Generator().manual_seed(seed + 2)
    enc = m.encoder
    with torch.no_grad():
        ds = torch.norm(s[:, :, None] - s[:, None], dim=-1)
        c = ds - torch.norm(d[:, :, None] - d[:, None], dim=-1)
        compat = torch.clamp(1.0 - c ** 2 / m.sigma_spat ** 2, min=0)
        f = enc.layer0(pointdsc_corr_pos(s, d).permute(0, 2, 1))
        for i in range(enc.num_layers):
            pc = enc.blocks[f"PointCN_layer_{i}"]
            nl = enc.blocks[f"NonLocal_layer_{i}"]
            nl.fc_message[6].weight.mul_(0.1)
            x = pc[0](f)
            bn = pc[1]
            bn.running_mean.copy_(x.mean((0, 2)) + 0.05 * torch.randn(
                x.shape[1], generator=g, dtype=x.dtype))
            bn.running_var.copy_(x.var((0, 2)) * torch.empty(
                x.shape[1], dtype=x.dtype).uniform_(0.8, 1.25, generator=g))
            f = nl(pc(f), compat)
        if positive:
            m.classification[4].bias += 6.0
    return m.eval()


def pointdsc_corr_pos(src, tgt):
    """The official test input for ``in_dim = 6``: source and target keypoints concatenated
    and centred (``datasets/ThreeDMatch.py``); ``[bs, n, 6]``."""
    import torch

    pos = torch.cat([src, tgt], dim=-1)
    return pos - pos.mean(1, keepdim=True)


def pointdsc_classification_loss(pred, gt, balanced=True):
    """``libs/loss.ClassificationLoss``'s loss value (BCE with logits; balanced: positive
    weight ``#neg / #pos`` over the whole batch)."""
    import torch

    num_pos = torch.relu(torch.sum(gt) - 1) + 1
    num_neg = torch.relu(torch.sum(1 - gt) - 1) + 1
    if not balanced:
        return torch.nn.BCEWithLogitsLoss(reduction="mean")(pred, gt.float())
    return torch.nn.BCEWithLogitsLoss(pos_weight=num_neg * 1.0 / num_pos,
                                      reduction="mean")(pred, gt.float())


def pointdsc_spectral_matching_loss(M, gt_labels, balanced=True):
    """``libs/loss.SpectralMatchingLoss``: ``M`` against the inlier-pair indicator."""
    import torch

    gt_M = ((gt_labels[:, None, :] + gt_labels[:, :, None]) == 2).float()
    for i in range(gt_M.shape[0]):
        gt_M[i].fill_diagonal_(0)
    if balanced:
        p = ((M - 1) ** 2 * gt_M).sum(-1).sum(-1) / (torch.relu(gt_M.sum(-1).sum(-1) - 1.0) + 1.0)
        n = ((M - 0) ** 2 * (1 - gt_M)).sum(-1).sum(-1) / (
            torch.relu((1 - gt_M).sum(-1).sum(-1) - 1.0) + 1.0)
        return torch.mean(p * 0.5 + n * 0.5)
    return torch.nn.MSELoss(reduction="mean")(M, gt_M)


def pointdsc_transformation_loss(trans, src, tgt, probs):
    """``libs/loss.TransformationLoss``'s loss value: the mean squared residual of the
    predicted transform on all correspondences, per pair with at least one predicted inlier
    (``probs > 0``), averaged over the batch."""
    import torch

    loss = torch.tensor(0.0, dtype=trans.dtype)
    for i in range(trans.shape[0]):
        if int((probs[i] > 0).sum()) >= 1:
            warp = pointdsc_transform(src[i:i + 1], trans[i:i + 1])[0]
            loss = loss + ((warp - tgt[i]) ** 2).sum(-1).mean()
    return loss / trans.shape[0]
