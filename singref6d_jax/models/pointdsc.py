"""PointDSC (Bai et al., CVPR 2021) in Flax: learned outlier rejection + registration.

The paper (§3, appendix) solves the query->reference relative pose with a pre-trained
PointDSC on the depth-projected correspondences. This is a port of the official model
(``XuyangBai/PointDSC``: ``models/PointDSC.py``, ``models/common.py``), proven equal to it
on seeded random weights (``tests/test_pointdsc.py`` against the torch restatement in
``testing/references.py``).

Stages, for each pair (``src`` = query-camera points, ``dst`` = reference-camera points,
``T`` maps ``src`` onto ``dst``, as :func:`singref6d_jax.pose.ransac`):

1. spatial compatibility ``C_ij = max(0, 1 - (|s_i - s_j| - |d_i - d_j|)² / sigma_d²)``;
2. the NonLocalNet encoder: a 1x1 "conv" from ``corr_pos`` (``in_dim`` 6: source and target
   points concatenated and centred), then ``num_layers`` x (PointCN: dense + BatchNorm +
   ReLU; non-local block: attention ``softmax(C * QKᵀ/√c)`` over the correspondences, an
   MLP with BatchNorm on the message, residual);
3. the classification head (32-32-1) -> one inlier logit per correspondence;
4. seeds: the official parallel NMS on the source-distance matrix (a correspondence is a
   local maximum if no other within ``nms_radius`` scores higher), sorted by
   ``logit * is_local_max`` (as the official: a non-maximum scores 0), at most
   ``floor(n * ratio)``; in training the ``floor(n * ratio)`` highest logits;
5. neural spectral matching per seed on its ``k`` feature-space neighbours: the feature
   (``max(0, 1 - (1 - fᵢ·fⱼ)/sigma²)``, ``sigma`` learned) x spatial consistency matrix,
   its leading eigenvector by power iteration (``num_iterations``; stopped when the
   pair's vectors are ``allclose`` to the last ones), one weighted Procrustes per seed;
6. fitness = inlier fraction at ``inlier_threshold``; the best seed's transform and its
   labels; the post-refinement of the official test path (``refine_iters`` weighted
   Procrustes on the inliers at ``refine_threshold``, weights ``1 / (1 + (r / thr)²)``,
   stopped when the inlier count repeats).

Differences from the official code, all for static shapes and batches: correspondences
come as ``N`` padded slots with a ``valid`` mask and padded slots change nothing (not the
centring, the compatibility, the softmax, the BatchNorm statistics, the k-NN, the seeds,
the fitness or the refinement); ``n`` above is the number of valid slots; the batch is
vmapped (the official test path asserts batch 1) and the power iteration's early stop is
per pair (the official one stops when the whole batch has converged); fewer valid slots
than ``min_correspondences`` (default ``k + 1``) or than one seed give ``valid=False`` with
status ``too_few_matches`` (between the two, each seed's neighbourhood is the other valid
slots: the official's ``k = n - 1``). Ties in the seed ranking go to the lower slot
(the official sort leaves their order to torch).

Units: the releases were trained on scenes (3DMatch: ``sigma_d`` 0.1 m; KITTI 1.2 m), our
objects are 0.05-0.3 m. Points are given in metres and multiplied by ``input_scale``
before the network (every threshold of the config is in those scaled units); the pose
comes back in metres. The default 10 makes the 3DMatch release's 0.1 inlier threshold
1 cm on the object, the RANSAC default.

Variables: ``{"params": ..., "batch_stats": ...}`` (plain nested dicts; BatchNorm kept
explicit so the same tree trains). ``params``: ``sigma [1]``, ``encoder/layer0``,
``encoder/pointcn_{i}/{conv,bn}``, ``encoder/nonlocal_{i}/{q,k,v,message_0..2,
message_bn_0..1}``, ``classification/fc_{0,1,2}`` (dense ``kernel [in, out]``, ``bias``;
BatchNorm ``scale``, ``bias``); ``batch_stats``: the BatchNorms' ``mean``, ``var``.
:mod:`singref6d_jax.convert.pointdsc` maps the official ``state_dict`` onto it.
"""

from __future__ import annotations

import dataclasses
import functools
from fractions import Fraction
from typing import Any, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from singref6d_jax import status as st
from singref6d_jax.pose import span_ratio
from singref6d_jax.checkpoint import (check_exact_keys, flatten_tree, load_npz, save_npz,
                                      shape_tree, unflatten_tree)

__all__ = ["CHECKPOINT_KIND", "PointDSCConfig", "PointDSCNet", "init", "param_shapes", "load",
           "save", "corr_pos", "compatibility", "forward_train", "apply", "inlier_labels",
           "check_inputs"]

CHECKPOINT_KIND = "pointdsc"
_NEG = -1e30


@dataclasses.dataclass(frozen=True)
class PointDSCConfig:
    """Architecture (``in_dim``, ``num_layers``, ``num_channels``: read from the weights by
    the converter) and test settings (the release's ``config.json``; thresholds in scaled
    units, see ``input_scale``).

    num_iterations: power-iteration steps of the spectral matching.
    ratio: at most ``floor(n * ratio)`` seeds for ``n`` valid correspondences.
    k: feature-space neighbours of each seed.
    inlier_threshold: residual below which a correspondence counts for a seed's fitness
      (and the labels).
    sigma_d: the spatial compatibility's length-difference scale.
    nms_radius: the seeds' NMS radius (the official test script uses the inlier threshold).
    refine_threshold, refine_iters: the post-refinement (the official uses 0.1 for 3DMatch
      and 1.2 otherwise, 20 iterations; 0 iterations = none).
    input_scale: metres -> model units (points are multiplied by it; the pose's translation
      divided back).
    min_inliers, min_inlier_fraction, min_span: acceptance, as :class:`~singref6d_jax.pose.
      RansacConfig`'s (inliers at ``inlier_threshold`` under the final pose).
    min_correspondences: fewer valid correspondences give ``too_few_matches``; 0 (default)
      means ``k + 1``. A smaller value runs pairs with ``n <= k`` as the official does (each
      seed's neighbourhood is the other ``n - 1``), e.g. for SIFT's few matches at wide
      viewpoint gaps; a pair needs one seed in any case.
    min_seeds: at least this many seeds (at most ``n``) where ``floor(n * ratio)`` is fewer;
      0 (default) is the official rule, under which fewer than ``1 / ratio``
      correspondences have no seed (``too_few_matches``).
    """
    in_dim: int = 6
    num_layers: int = 12
    num_channels: int = 128
    num_iterations: int = 10
    ratio: float = 0.1
    k: int = 40
    inlier_threshold: float = 0.1
    sigma_d: float = 0.1
    nms_radius: float = 0.1
    refine_threshold: float = 0.1
    refine_iters: int = 20
    input_scale: float = 10.0
    min_inliers: int = 3
    min_inlier_fraction: float = 0.15
    min_span: float = 0.05
    min_correspondences: int = 0
    min_seeds: int = 0

    def __post_init__(self):
        if self.in_dim not in (3, 6, 9):
            raise ValueError(f"in_dim: got {self.in_dim}, expected 3 (src - dst), 6 (src, dst "
                             "centred) or 9 (src, dst, src - dst): the official inputs")
        for name in ("num_layers", "num_channels", "num_iterations", "k"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: got {getattr(self, name)}, expected >= 1")
        if self.num_channels % 2:
            raise ValueError(f"num_channels: got {self.num_channels}, expected an even number")
        if not 0.0 < self.ratio <= 1.0:
            raise ValueError(f"ratio: got {self.ratio}, expected a fraction in (0, 1]")
        for name in ("inlier_threshold", "sigma_d", "nms_radius", "refine_threshold",
                     "input_scale"):
            if not float(getattr(self, name)) > 0:
                raise ValueError(f"{name}: got {getattr(self, name)}, expected > 0")
        if self.refine_iters < 0:
            raise ValueError(f"refine_iters: got {self.refine_iters}, expected >= 0")
        if self.min_inliers < 3:
            raise ValueError(f"min_inliers: got {self.min_inliers}, expected >= 3")
        if self.min_seeds < 0:
            raise ValueError(f"min_seeds: got {self.min_seeds}, expected >= 0 (0: the "
                             "official floor(n * ratio))")
        if self.min_correspondences < 0:
            raise ValueError(f"min_correspondences: got {self.min_correspondences}, expected "
                             ">= 0 (0: k + 1)")
        for name in ("min_inlier_fraction", "min_span"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}: got {getattr(self, name)}, expected a fraction in "
                                 "[0, 1]")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "PointDSCConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"PointDSC config: unknown keys {unknown}, expected some of "
                             f"{sorted(names)}")
        return cls(**dict(d))

    @property
    def min_needed(self) -> int:
        """Valid correspondences below which a pair is ``too_few_matches``: 3 points always,
        ``k + 1`` unless ``min_correspondences`` says otherwise (and a pair without a seed,
        see ``min_seeds``, is too few as well)."""
        return max(3, self.min_correspondences or self.k + 1)

    @property
    def arch(self) -> tuple[int, int, int]:
        return (self.in_dim, self.num_layers, self.num_channels)


# ----------------------------------------------------------------------------- network

class MaskedBatchNorm(nn.Module):
    """PyTorch ``BatchNorm1d`` over ``[B, N, C]`` with a ``[B, N]`` mask: in training the
    statistics of the valid entries (biased variance to normalise; running statistics
    updated with momentum 0.1 and the unbiased variance, as torch); else the running ones."""
    features: int
    eps: float = 1e-5
    momentum: float = 0.1

    @nn.compact
    def __call__(self, x, mask, train: bool):
        scale = self.param("scale", nn.initializers.ones, (self.features,))
        bias = self.param("bias", nn.initializers.zeros, (self.features,))
        mean = self.variable("batch_stats", "mean", lambda: jnp.zeros((self.features,)))
        var = self.variable("batch_stats", "var", lambda: jnp.ones((self.features,)))
        if train:
            w = mask[..., None].astype(x.dtype)
            n = jnp.maximum(jnp.sum(w), 1.0)
            mu = jnp.sum(x * w, (0, 1)) / n
            v = jnp.sum(jnp.square((x - mu) * w), (0, 1)) / n
            if not self.is_initializing():
                m = self.momentum
                mean.value = (1 - m) * mean.value + m * mu
                var.value = (1 - m) * var.value + m * v * n / jnp.maximum(n - 1.0, 1.0)
        else:
            mu, v = mean.value, var.value
        return (x - mu) * jax.lax.rsqrt(v + self.eps) * scale + bias


class PointCN(nn.Module):
    features: int

    @nn.compact
    def __call__(self, x, mask, train):
        x = nn.Dense(self.features, name="conv")(x)
        return nn.relu(MaskedBatchNorm(self.features, name="bn")(x, mask, train))


class NonLocalBlock(nn.Module):
    features: int

    @nn.compact
    def __call__(self, f, compat, mask, train):
        c, h = self.features, self.features // 2
        q = nn.Dense(c, name="q")(f)
        k = nn.Dense(c, name="k")(f)
        v = nn.Dense(c, name="v")(f)
        logits = jnp.einsum("boc,bic->boi", q, k) / np.float32(np.sqrt(c))
        a = jnp.where(mask[:, None, :], compat * logits, _NEG)
        msg = jnp.einsum("boi,bic->boc", jax.nn.softmax(a, axis=-1), v)
        msg = nn.Dense(h, name="message_0")(msg)
        msg = nn.relu(MaskedBatchNorm(h, name="message_bn_0")(msg, mask, train))
        msg = nn.Dense(h, name="message_1")(msg)
        msg = nn.relu(MaskedBatchNorm(h, name="message_bn_1")(msg, mask, train))
        return f + nn.Dense(c, name="message_2")(msg)


class Encoder(nn.Module):
    num_layers: int
    features: int

    @nn.compact
    def __call__(self, pos, compat, mask, train):
        f = nn.Dense(self.features, name="layer0")(pos)
        for i in range(self.num_layers):
            f = PointCN(self.features, name=f"pointcn_{i}")(f, mask, train)
            f = NonLocalBlock(self.features, name=f"nonlocal_{i}")(f, compat, mask, train)
        return f


class PointDSCNet(nn.Module):
    """Encoder + classification head: ``(features [B, N, C], logits [B, N], sigma [])``."""
    num_layers: int
    features: int

    @nn.compact
    def __call__(self, pos, compat, mask, train: bool = False):
        sigma = self.param("sigma", nn.initializers.ones, (1,))
        f = Encoder(self.num_layers, self.features, name="encoder")(pos, compat, mask, train)
        return f, _Head(name="classification")(f), sigma[0]


class _Head(nn.Module):
    @nn.compact
    def __call__(self, f):
        x = nn.relu(nn.Dense(32, name="fc_0")(f))
        x = nn.relu(nn.Dense(32, name="fc_1")(x))
        return nn.Dense(1, name="fc_2")(x)[..., 0]


# ----------------------------------------------------------------------------- variables

def _net(cfg: PointDSCConfig) -> PointDSCNet:
    return PointDSCNet(cfg.num_layers, cfg.num_channels)


@functools.lru_cache(maxsize=16)
def _shapes(arch: tuple[int, int, int]) -> tuple:
    in_dim, layers, ch = arch
    f = lambda k: _net(PointDSCConfig(in_dim=in_dim, num_layers=layers, num_channels=ch)).init(
        k, jnp.zeros((1, 4, in_dim)), jnp.zeros((1, 4, 4)), jnp.ones((1, 4), bool))
    tree = jax.eval_shape(f, jax.random.PRNGKey(0))
    return tuple(shape_tree({c: tree[c] for c in ("params", "batch_stats")}).items())


def param_shapes(cfg: PointDSCConfig) -> dict[str, tuple[int, ...]]:
    """Flat ``{"params/encoder/layer0/kernel": shape, "batch_stats/...": shape}`` of ``cfg``'s
    architecture (abstract, cached)."""
    return dict(_shapes(cfg.arch))


def init(key: jax.Array, cfg: PointDSCConfig) -> dict:
    """Random variables as the official init: dense kernels Xavier-normal (gain 1), biases
    as torch's ``Conv1d`` default (U(±1/√fan_in)), BatchNorm scale 1 / bias 0 / running mean
    0 / var 1, ``sigma`` 1."""
    if not isinstance(cfg, PointDSCConfig):
        raise ValueError(f"cfg: got {type(cfg).__name__}, expected PointDSCConfig")
    flat = param_shapes(cfg)
    keys = jax.random.split(key, len(flat))
    out = {}
    for kk, (name, shp) in zip(keys, sorted(flat.items())):
        leaf = name.rsplit("/", 1)[1]
        if name.startswith("batch_stats/"):
            arr = jnp.zeros(shp) if leaf == "mean" else jnp.ones(shp)
        elif leaf == "kernel":
            std = np.sqrt(2.0 / (shp[0] + shp[1]))
            arr = std * jax.random.normal(kk, shp, jnp.float32)
        elif leaf == "bias" and "/bn" not in name and "message_bn" not in name:
            fan_in = flat[name[:-len("bias")] + "kernel"][0]
            arr = jax.random.uniform(kk, shp, jnp.float32, -1.0, 1.0) / np.sqrt(fan_in)
        elif leaf in ("scale", "sigma"):
            arr = jnp.ones(shp)
        else:
            arr = jnp.zeros(shp)
        out[name] = jnp.asarray(arr, jnp.float32)
    return unflatten_tree(out)


def save(path, variables: Mapping, cfg: PointDSCConfig, extra: Mapping | None = None):
    """Write ``variables`` as ``.npz`` + ``.json`` sidecar (the format :func:`load` and
    ``singref6d weights`` read). Returns the paths from :func:`~singref6d_jax.checkpoint.
    save_npz`."""
    check_exact_keys(param_shapes(cfg), shape_tree(dict(variables)), "PointDSC variables")
    conf = cfg.to_dict()
    if extra:
        conf = {**conf, "extra": dict(extra)}
    flat = {k: np.asarray(v, np.float32) for k, v in flatten_tree(dict(variables)).items()}
    return save_npz(path, unflatten_tree(flat), conf, kind=CHECKPOINT_KIND)


def load(path) -> tuple[dict, PointDSCConfig]:
    """Load converted / trained PointDSC weights (``.npz`` + ``.json`` sidecar). Returns
    ``(variables, cfg)``; errors name the file (missing, truncated, another model's file,
    arrays that do not fit the sidecar's architecture)."""
    arrays, conf = load_npz(path, kind=CHECKPOINT_KIND, what="PointDSC weights")
    conf = {k: v for k, v in dict(conf).items() if k != "extra"}
    cfg = PointDSCConfig.from_dict(conf)
    check_exact_keys(param_shapes(cfg), shape_tree(arrays), f"PointDSC ({path})")
    return jax.tree_util.tree_map(lambda v: jnp.asarray(v, jnp.float32), arrays), cfg


# ----------------------------------------------------------------------------- inputs

def check_inputs(src, dst, valid=None) -> None:
    """Host-side checks of ``src``/``dst`` ``[B, N, 3]`` and ``valid`` ``[B, N]``."""
    for name, a in (("src", src), ("dst", dst)):
        shape = np.shape(a)
        if len(shape) != 3 or shape[-1] != 3:
            raise ValueError(f"{name}: got shape {tuple(shape)}, expected [B, N, 3] points "
                             "(metres)")
        if not jnp.issubdtype(getattr(a, "dtype", np.asarray(a).dtype), jnp.floating):
            raise ValueError(f"{name}: got dtype {getattr(a, 'dtype', None)}, expected floats")
    if np.shape(src) != np.shape(dst):
        raise ValueError(f"dst: got shape {tuple(np.shape(dst))}, expected the shape of src "
                         f"{tuple(np.shape(src))}")
    if np.shape(src)[1] < 2:
        raise ValueError(f"src: got {np.shape(src)[1]} correspondence slots, expected >= 2")
    if valid is not None and np.shape(valid) != np.shape(src)[:2]:
        raise ValueError(f"valid: got shape {tuple(np.shape(valid))}, expected "
                         f"{tuple(np.shape(src)[:2])}")


def _prepare(cfg, src, dst, valid):
    src = jnp.asarray(src, jnp.float32)
    dst = jnp.asarray(dst, jnp.float32)
    valid = (jnp.ones(src.shape[:2], bool) if valid is None else jnp.asarray(valid, bool))
    valid = valid & jnp.all(jnp.isfinite(src), -1) & jnp.all(jnp.isfinite(dst), -1)
    s = np.float32(cfg.input_scale)
    src = jnp.where(valid[..., None], src * s, 0.0)
    dst = jnp.where(valid[..., None], dst * s, 0.0)
    return src, dst, valid


def corr_pos(cfg: PointDSCConfig, src, dst, valid):
    """The network input as the official datasets form it (``[B, N, in_dim]``): 6 = source
    and target concatenated and centred on the valid slots' mean; 3 = ``src - dst``;
    9 = ``src, dst, src - dst``. Zero at invalid slots."""
    if cfg.in_dim == 3:
        pos = src - dst
    elif cfg.in_dim == 9:
        pos = jnp.concatenate([src, dst, src - dst], -1)
    else:
        pos = jnp.concatenate([src, dst], -1)
        w = valid[..., None].astype(pos.dtype)
        mean = jnp.sum(pos * w, 1, keepdims=True) / jnp.maximum(jnp.sum(w, 1, keepdims=True), 1)
        pos = pos - mean
    return jnp.where(valid[..., None], pos, 0.0)


def _pdist(x):
    """``|x_i - x_j|`` over the last-but-one axis (as the official: the norm of the
    differences), summed coordinate by coordinate: one fused loop over ``[..., N, N]``
    (XLA:CPU lays the ``[..., N, N, 3]`` reduction out ~30x slower)."""
    out = 0.0
    for c in range(x.shape[-1]):
        out = out + jnp.square(x[..., :, None, c] - x[..., None, :, c])
    return jnp.sqrt(out)


def compatibility(src, dst, valid, sigma_d):
    """``(C [B, N, N], src distances [B, N, N])``: ``C = max(0, 1 - (|s_i - s_j| -
    |d_i - d_j|)² / sigma_d²)``, 0 where either slot is invalid."""
    ds = _pdist(src)
    c = ds - _pdist(dst)
    C = jnp.maximum(1.0 - jnp.square(c) / np.float32(sigma_d) ** 2, 0.0)
    vv = valid[..., :, None] & valid[..., None, :]
    return jnp.where(vv, C, 0.0), ds


def inlier_labels(T, src, dst, valid, cfg: PointDSCConfig):
    """Ground-truth labels (``[B, N]`` bool): ``|R src + t - dst| < inlier_threshold /
    input_scale`` (metres), False at invalid slots. ``T [B, 4, 4]`` in metres."""
    src = jnp.asarray(src, jnp.float32)
    dst = jnp.asarray(dst, jnp.float32)
    r = jnp.linalg.norm(jnp.einsum("bij,bnj->bni", T[:, :3, :3], src) + T[:, None, :3, 3]
                        - dst, axis=-1)
    return jnp.asarray(valid, bool) & (r < cfg.inlier_threshold / cfg.input_scale)


# ----------------------------------------------------------------------------- geometry

def _rigid(A, B, w):
    """The official ``rigid_transform_3d`` (weighted Kabsch, centroids over ``sum(w) +
    1e-6``) for ``A, B [..., n, 3]``, ``w [..., n]`` -> ``[..., 4, 4]``."""
    ws = jnp.sum(w, -1)[..., None, None] + 1e-6
    ca = jnp.sum(A * w[..., None], -2, keepdims=True) / ws
    cb = jnp.sum(B * w[..., None], -2, keepdims=True) / ws
    H = jnp.einsum("...ni,...n,...nj->...ij", A - ca, w, B - cb)
    U, _, Vh = jnp.linalg.svd(H)
    V = jnp.swapaxes(Vh, -1, -2)
    Ut = jnp.swapaxes(U, -1, -2)
    d = jnp.linalg.det(V @ Ut)
    D = jnp.ones(H.shape[:-1]).at[..., 2].set(d)
    R = (V * D[..., None, :]) @ Ut
    t = jnp.swapaxes(cb, -1, -2) - R @ jnp.swapaxes(ca, -1, -2)
    T = jnp.concatenate([R, t], -1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0]), T.shape[:-2] + (1, 4))
    return jnp.concatenate([T, bottom], -2)


def _residuals(T, src, dst):
    """``|R src + t - dst|`` for ``T [..., 4, 4]`` and ``src, dst [N, 3]`` -> ``[..., N]``."""
    p = jnp.einsum("...ij,nj->...ni", T[..., :3, :3], src) + T[..., None, :3, 3]
    return jnp.linalg.norm(p - dst, axis=-1)


def _count(n, ratio):
    """``floor(n * ratio)`` in integers (``ratio`` as a fraction with denominator <= 10⁴)."""
    fr = Fraction(ratio).limit_denominator(10_000)
    return (n * fr.numerator) // fr.denominator


def _static_sizes(cfg: PointDSCConfig, n_slots: int) -> tuple[int, int]:
    """(seed slots, neighbours) for ``n_slots`` correspondence slots."""
    seeds = max(1, int(_count(n_slots, cfg.ratio)), min(cfg.min_seeds, n_slots))
    return seeds, max(1, min(cfg.k, n_slots - 1))


def _nms_seeds(dist, scores, valid, radius, num):
    """The official parallel NMS: local maxima of ``scores`` within ``radius``, ranked by
    ``score * is_local_max``; the ``num`` best slots (invalid slots last)."""
    rel = (scores[:, None] >= scores[None, :]) | (dist >= radius) | ~valid[None, :]
    key = scores * jnp.all(rel, -1).astype(scores.dtype)
    return jax.lax.top_k(jnp.where(valid, key, _NEG), num)[1]


def _knn(rows, f, valid, k):
    """The ``k`` nearest neighbours in feature space (``2 - 2 fᵢ·fⱼ``) of the slots ``rows``
    (the seeds: the official computes every row and keeps the seeds'), self excluded as the
    official (the nearest of ``k + 1`` dropped); ``[len(rows), k]``."""
    d = jnp.where(valid[None, :], -(2.0 - 2.0 * (f[rows] @ f.T)), _NEG)
    # the barrier keeps XLA from folding the slice into the TopK (10x slower on CPU)
    return jax.lax.optimization_barrier(jax.lax.top_k(d, k + 1)[1])[:, 1:]


def _power(M, active, iters):
    """Leading eigenvectors ``[S, k]`` of ``M [S, k, k]`` by the official power iteration:
    stopped at the first step whose vectors are ``allclose`` (rtol 1e-5, atol 1e-8) to the
    previous ones, over this pair's active seeds."""
    def body(_, carry):
        v, done = carry
        new = jnp.einsum("sij,sj->si", M, v)
        new = new / (jnp.linalg.norm(new, axis=-1, keepdims=True) + 1e-6)
        close = jnp.all(jnp.where(active[:, None],
                                  jnp.abs(new - v) <= 1e-8 + 1e-5 * jnp.abs(v), True))
        return jnp.where(done, v, new), done | close

    v0 = jnp.ones(M.shape[:-1], M.dtype)
    return jax.lax.fori_loop(0, iters, body, (v0, jnp.array(False)))[0]


def _seed_transforms(cfg, seeds, active, f, src, dst, valid, sigma, k):
    """Per seed: its k-NN, the spectral weights and the weighted Procrustes; then fitness,
    the best seed, its transform and labels (the official ``cal_seed_trans``)."""
    nbr = _knn(seeds, f, valid, k)                                  # [S, k]
    # with fewer than k + 1 valid slots the padded neighbours drop out of the spectral
    # matching: the official's k = n - 1 for that pair
    nb_ok = valid[nbr].astype(f.dtype)
    kf = f[nbr]                                                     # [S, k, C]
    fM = jnp.maximum(1.0 - (1.0 - kf @ jnp.swapaxes(kf, -1, -2)) / sigma ** 2, 0.0)
    sk, tk = src[nbr], dst[nbr]                                     # [S, k, 3]
    dd = _pdist(sk) - _pdist(tk)
    sM = jnp.maximum(1.0 - jnp.square(dd) / np.float32(cfg.sigma_d) ** 2, 0.0)
    M = fM * sM * (1.0 - jnp.eye(k, dtype=fM.dtype)) * nb_ok[:, :, None] * nb_ok[:, None, :]
    w = _power(M, active, cfg.num_iterations)
    w = w / (jnp.sum(w, -1, keepdims=True) + 1e-6)
    Ts = _rigid(sk, tk, w)                                          # [S, 4, 4]
    r = _residuals(Ts, src, dst)                                    # [S, N]
    n = jnp.maximum(jnp.sum(valid), 1)
    fit = jnp.sum((r < cfg.inlier_threshold) & valid[None], -1) / n
    fit = jnp.where(active, fit, -1.0)
    best = jnp.argmax(fit)
    labels = (r[best] < cfg.inlier_threshold) & valid
    return Ts, fit, best, labels


def _refine(cfg, T, src, dst, valid):
    """The official post-refinement (weights ``1/(1 + (r/thr)²)`` on the inliers; stopped
    when the inlier count repeats)."""
    thr = np.float32(cfg.refine_threshold)

    def body(_, carry):
        T, prev, done = carry
        r = _residuals(T, src, dst)
        inl = (r < thr) & valid
        num = jnp.sum(inl).astype(jnp.int32)
        stop = done | (num == prev)
        w = jnp.where(inl, 1.0 / (1.0 + jnp.square(r / thr)), 0.0)
        newT = _rigid(src, dst, w)
        return (jnp.where(stop, T, newT), jnp.where(stop, prev, num), stop)

    if cfg.refine_iters == 0:
        return T
    return jax.lax.fori_loop(0, cfg.refine_iters, body,
                             (T, jnp.int32(0), jnp.array(False)))[0]


# ----------------------------------------------------------------------------- forward

def _network(variables, cfg, src, dst, valid, train):
    C, ds = compatibility(src, dst, valid, cfg.sigma_d)
    pos = corr_pos(cfg, src, dst, valid)
    net = _net(cfg)
    v = {"params": variables["params"], "batch_stats": variables["batch_stats"]}
    if train:
        (f, logits, sigma), upd = net.apply(v, pos, C, valid, True, mutable=["batch_stats"])
        stats = upd["batch_stats"]
    else:
        f, logits, sigma = net.apply(v, pos, C, valid, False)
        stats = variables["batch_stats"]
    nf = f / jnp.maximum(jnp.linalg.norm(f, axis=-1, keepdims=True), 1e-12)
    return nf, logits, sigma, ds, stats


def _active(cfg, valid, S):
    n = jnp.sum(valid, -1).astype(jnp.int32)
    num = jnp.maximum(_count(n, cfg.ratio), jnp.minimum(cfg.min_seeds, n))
    return jnp.arange(S)[None, :] < num[:, None], n


def forward_train(variables: Mapping, cfg: PointDSCConfig, src, dst, valid=None):
    """The official training forward (``[B, N, 3]`` metres, ``valid [B, N]``): BatchNorm on
    the batch statistics of the valid slots; seeds = the highest logits. Returns ``(out,
    batch_stats)``: ``out["logits"] [B, N]``, ``out["M"] [B, N, N]`` (``clip(1 - (1 -
    fᵢ·fⱼ)/sigma², 0, 1)``, 0 on the diagonal and at invalid slots), ``out["final_trans"]``
    ``[B, 4, 4]`` (the best seed's transform, metres; no post-refinement), ``out["seeds"]``,
    ``out["seed_active"]``; ``batch_stats`` the updated running statistics."""
    src, dst, valid = _prepare(cfg, src, dst, valid)
    nf, logits, sigma, _, stats = _network(variables, cfg, src, dst, valid, True)
    Nn = src.shape[1]
    M = jnp.clip(1.0 - (1.0 - nf @ jnp.swapaxes(nf, -1, -2)) / sigma ** 2, 0.0, 1.0)
    vv = valid[:, :, None] & valid[:, None, :] & ~jnp.eye(Nn, dtype=bool)
    M = jnp.where(vv, M, 0.0)
    S, k = _static_sizes(cfg, Nn)
    active, _ = _active(cfg, valid, S)
    seeds = jax.lax.top_k(jnp.where(valid, logits, _NEG), S)[1]
    Ts, _, best, _ = jax.vmap(
        lambda sd, a, f, s, d, v: _seed_transforms(cfg, sd, a, f, s, d, v, sigma, k))(
        seeds, active, nf, src, dst, valid)
    final = jnp.take_along_axis(Ts, best[:, None, None, None], 1)[:, 0]
    out = {"logits": jnp.where(valid, logits, 0.0), "M": M, "final_trans": _unscale(cfg, final),
           "seeds": seeds, "seed_active": active}
    return out, stats


def _unscale(cfg, T):
    return T.at[..., :3, 3].divide(np.float32(cfg.input_scale))


def _test_single(cfg, sigma, k, S, nf, logits, ds, src, dst, valid, active, n):
    seeds = _nms_seeds(ds, logits, valid, cfg.nms_radius, S)
    Ts, fit, best, labels = _seed_transforms(cfg, seeds, active, nf, src, dst, valid, sigma, k)
    T = _refine(cfg, Ts[best], src, dst, valid)
    inl = (_residuals(T, src, dst) < cfg.inlier_threshold) & valid
    num = jnp.sum(inl).astype(jnp.int32)
    support = (num >= cfg.min_inliers) & (num >= cfg.min_inlier_fraction * n)
    spans = span_ratio(src, inl, valid) >= cfg.min_span
    finite = jnp.all(jnp.isfinite(T))
    enough = (n >= cfg.min_needed) & jnp.any(active)
    ok = enough & finite & support & spans
    status = jnp.where(support & ~spans, st.DEGENERATE_INLIERS, st.NO_CONSENSUS)
    status = jnp.where(~enough, st.TOO_FEW_MATCHES, status)
    status = jnp.where(ok, st.OK, status).astype(jnp.int32)
    conf = jnp.where(ok, num / jnp.maximum(n, 1), 0.0).astype(jnp.float32)
    return {"T_raw": T, "labels": labels, "seeds": seeds, "fitness": fit, "best": best,
            "seed_trans": Ts, "inliers": inl & ok, "num_inliers": jnp.where(ok, num, 0),
            "valid": ok, "status": status, "confidence": conf}


def apply(variables: Mapping, cfg: PointDSCConfig, src, dst, valid=None) -> dict:
    """The official test path for a batch (``src, dst [B, N, 3]`` metres, ``valid [B, N]``
    bool, default all; non-finite points count as invalid). Jit-able, one trace per shape.

    Returns a dict of ``[B, ...]`` arrays: ``T [B, 4, 4]`` the refined ``src -> dst`` pose
    in metres (identity where not ``valid``); ``T_raw`` the same before the validity mask;
    ``labels [B, N]`` the best seed's inlier labels (the official ``final_labels``: before
    the refinement); ``logits [B, N]``; ``seeds [B, S]`` slot indices and ``seed_active
    [B, S]``; ``fitness [B, S]`` (-1 for inactive seeds); ``best [B]``; ``seed_trans [B, S,
    4, 4]`` (metres); ``inliers [B, N]`` under ``T`` at ``inlier_threshold``;
    ``num_inliers``, ``valid``, ``status`` (:mod:`singref6d_jax.status`: ``too_few_matches``
    with fewer than ``k + 1`` valid slots or no seed, ``no_consensus`` / ``degenerate_inliers``
    by the acceptance rules) and ``confidence`` (inlier fraction; 0 if invalid)."""
    src, dst, valid = _prepare(cfg, src, dst, valid)
    nf, logits, sigma, ds, _ = _network(variables, cfg, src, dst, valid, False)
    S, k = _static_sizes(cfg, src.shape[1])
    active, n = _active(cfg, valid, S)
    out = jax.vmap(lambda *a: _test_single(cfg, sigma, k, S, *a))(
        nf, logits, ds, src, dst, valid, active, n)
    out["T_raw"] = _unscale(cfg, out["T_raw"])
    out["seed_trans"] = _unscale(cfg, out["seed_trans"])
    eye = jnp.eye(4, dtype=jnp.float32)
    out["T"] = jnp.where(out["valid"][:, None, None], out["T_raw"], eye)
    out["logits"] = jnp.where(valid, logits, 0.0)
    out["seed_active"] = active
    return out
