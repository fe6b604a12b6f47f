"""Correspondence sets for training PointDSC, made from our synthetic renderer, and the
official augmentation.

One sample is one query/reference pair of :func:`singref6d_jax.evaluate.pairs.
synthetic_specs` (random object, viewpoint, relative rotation in [0, 180) degrees, two
backgrounds), processed as the pipeline's SIFT path processes it (``PipelineConfig(depth=
"oracle", matcher="sift")``): full-frame depth, one ROI crop of RGB, mask, depth and K
around each mask (:func:`singref6d_jax.roi.crop_view`, ``crop_size`` x ``crop_size``,
``crop_margin``), SIFT matches inside the two crop masks (:func:`singref6d_jax.matching.
sift.sift_match`, the ratio drawn per pair from ``sift_ratios``), back-projected with the
crop depth and crop K (:func:`singref6d_jax.correspondence.matches_to_points`): query points
-> ``src``, reference points -> ``dst``, ``T = T_ref @ inv(T_query)`` maps the query camera
onto the reference camera (``dst ≈ R src + t``). A seeded ``noisy_fraction`` of the pairs
sees depth corrupted as a monocular model errs (:func:`singref6d_jax.data.depth_noise.
corrupt_pair` with ``depth_noise`` on the full frames, before the crop, as ``scripts/
evaluate.py --depth-noise`` does). Labels: ``|R src + t - dst| < inlier_threshold_m`` (the
formula of :func:`singref6d_jax.models.pointdsc.inlier_labels`). Slots: the best
``num_slots`` matches by SIFT score, padded with a ``valid`` mask; pairs with fewer than
``min_matches`` valid correspondences are skipped and counted (the official dataset skips
pairs with fewer than 10).

Seeds: ``scripts/evaluate.py --dataset synthetic`` draws its pairs with
``synthetic_specs(n, seed)`` for ``--seed`` (RESULTS.md uses seeds 0-3: tuning 0-1, held
out 2-3; its renders use seeds ``seed * 100003 + i``). Training uses :data:`TRAIN_SEED`
(1000) and validation :data:`VAL_SEED` (1001): other viewpoints, other textures and
backgrounds draws, other render seeds (``100003000 + i``); :func:`pair_specs` refuses the
evaluation's seeds :data:`EVAL_SEEDS` (0-99). Everything is a function of (seed, pair
index): the same arguments give the same arrays whatever the number of workers.

Rendering and SIFT are the slow part (about 0.3 s a pair at 640 x 480 on one core), so a
dataset is made once (:func:`make_dataset`, in ``workers`` processes) and saved to one
``.npz`` (:func:`save_dataset` / :func:`load_dataset`; splits as ``"train/src"``, ...,
plus a JSON ``meta``).

Augmentation (:func:`augment`, JAX, jitted into the train step; the official
``datasets/ThreeDMatch.py`` + ``utils/SE3.py``): swap query and reference with probability
1/2 (``T -> inv(T)``); add uniform ``[0, jitter)`` noise to every coordinate of both
sides; rotate and translate ``dst`` by a random ``A`` and update the ground truth to
``A @ T``: three angles uniform in ``[0, 2 pi * rotation)`` composed as ``Rx @ Ry @ Rz``
(``axes`` 3; 1: one of the three at random; 0: none), a translation uniform in
``[0, translation)`` per axis. Optional injected outliers (the official's, deprecated
there, off by default): ``outlier_fraction`` of the valid count is drawn into padded
slots, Gaussian around each side's valid points (their mean and standard deviation).
The train step recomputes the labels from the augmented ground truth.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import hashlib
import json
import math
import multiprocessing
import os
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Mapping

import numpy as np

__all__ = ["TRAIN_SEED", "VAL_SEED", "EVAL_SEEDS", "SAMPLE_KEYS", "CorrespondenceConfig",
           "AugmentConfig", "pair_specs", "gt_labels", "pair_correspondences", "make_split",
           "make_dataset", "save_dataset", "load_dataset", "dataset_id", "augment",
           "random_rotation"]

TRAIN_SEED = 1000
VAL_SEED = 1001
EVAL_SEEDS = range(0, 100)
# per-sample arrays of a split (leading axis = samples)
SAMPLE_KEYS = ("src", "dst", "valid", "labels", "T", "noisy", "sift_ratio", "angle_deg",
               "num_valid", "pair_index")
_FORMAT = "singref6d-pointdsc-correspondences"


@dataclass(frozen=True)
class CorrespondenceConfig:
    """How a pair becomes a correspondence set (module docstring).

    num_slots: padded correspondence slots N. hw: rendered frame size (H, W).
    crop_size, crop_margin: the pipeline's ROI crop. sift_ratios: Lowe ratios, one drawn per
    pair (0.8 is the pipeline's; looser ones give more matches and more outliers).
    sift_nfeatures: SIFT keypoints per crop. noisy_fraction: fraction of pairs with corrupted
    depth. depth_noise: their :func:`~singref6d_jax.data.depth_noise.parse_depth_noise` spec.
    inlier_threshold_m: the labels' residual threshold (PointDSC's 0.1 / input_scale 10).
    min_matches: fewer valid correspondences skip the pair.
    """
    num_slots: int = 256
    hw: tuple = (480, 640)
    crop_size: int = 256
    crop_margin: float = 0.1
    sift_ratios: tuple = (0.8, 0.9, 1.0)
    sift_nfeatures: int = 4000
    noisy_fraction: float = 0.5
    depth_noise: str = "mild"
    inlier_threshold_m: float = 0.01
    min_matches: int = 10

    def __post_init__(self):
        from singref6d_jax.data.depth_noise import parse_depth_noise

        object.__setattr__(self, "hw", tuple(int(v) for v in self.hw))
        object.__setattr__(self, "sift_ratios", tuple(float(r) for r in self.sift_ratios))
        if self.num_slots < 2:
            raise ValueError(f"num_slots: got {self.num_slots}, expected >= 2")
        if not self.sift_ratios or any(not 0 < r <= 1 for r in self.sift_ratios):
            raise ValueError(f"sift_ratios: got {self.sift_ratios}, expected ratios in (0, 1]")
        if not 0.0 <= self.noisy_fraction <= 1.0:
            raise ValueError(f"noisy_fraction: got {self.noisy_fraction}, expected in [0, 1]")
        if not self.inlier_threshold_m > 0:
            raise ValueError(f"inlier_threshold_m: got {self.inlier_threshold_m}, expected > 0")
        parse_depth_noise(self.depth_noise)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        return {**d, "hw": list(self.hw), "sift_ratios": list(self.sift_ratios)}


@dataclass(frozen=True)
class AugmentConfig:
    """The official augmentation (module docstring): ``rotation`` (fraction of 2 pi per
    angle; the release's ``augment_rotation`` 1.0), ``axes`` (``augment_axis``: 0, 1 or 3;
    the release's 3), ``translation`` (metres, uniform ``[0, t)`` per axis; the release's
    0.5), ``jitter`` (metres, uniform ``[0, j)`` per coordinate: the official 0.005 scene
    units at our ``input_scale`` 10), ``swap`` (query/reference at random),
    ``outlier_fraction`` (injected outliers, a fraction of the valid count; 0 = none)."""
    rotation: float = 1.0
    axes: int = 3
    translation: float = 0.5
    jitter: float = 0.0005
    swap: bool = True
    outlier_fraction: float = 0.0

    def __post_init__(self):
        if self.axes not in (0, 1, 3):
            raise ValueError(f"axes: got {self.axes}, expected 0, 1 or 3 (augment_axis)")
        for name in ("rotation", "translation", "jitter", "outlier_fraction"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: got {getattr(self, name)}, expected >= 0")

    @classmethod
    def none(cls) -> "AugmentConfig":
        return cls(rotation=0.0, axes=0, translation=0.0, jitter=0.0, swap=False)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


# ------------------------------------------------------------------------------- pairs

def pair_specs(n_pairs: int, seed: int):
    """The ``n_pairs`` synthetic pair specs of ``seed`` (:func:`~singref6d_jax.evaluate.
    pairs.synthetic_specs`); the evaluation's seeds :data:`EVAL_SEEDS` are refused."""
    from singref6d_jax.evaluate.pairs import synthetic_specs

    if int(seed) in EVAL_SEEDS:
        raise ValueError(f"seed: got {seed}, expected a seed outside {EVAL_SEEDS.start}-"
                         f"{EVAL_SEEDS.stop - 1} (scripts/evaluate.py's synthetic sets); the "
                         f"training sets use {TRAIN_SEED} (train) and {VAL_SEED} (val)")
    return synthetic_specs(n_pairs, int(seed))


def gt_labels(T, src, dst, valid, threshold_m: float):
    """``|R src + t - dst| < threshold_m`` and ``valid`` (``[..., N]`` bool; ``T [..., 4,
    4]`` metres), the formula of :func:`singref6d_jax.models.pointdsc.inlier_labels`."""
    import jax.numpy as jnp

    src = jnp.asarray(src, jnp.float32)
    dst = jnp.asarray(dst, jnp.float32)
    T = jnp.asarray(T, jnp.float32)
    r = jnp.linalg.norm(jnp.einsum("...ij,...nj->...ni", T[..., :3, :3], src)
                        + T[..., None, :3, 3] - dst, axis=-1)
    return jnp.asarray(valid, bool) & (r < threshold_m)


@lru_cache(maxsize=None)
def _programs(crop_size: int, margin: float):
    import jax

    from singref6d_jax.correspondence import matches_to_points
    from singref6d_jax.roi import crop_view

    crop = jax.jit(lambda rgb, m, K, d: crop_view(rgb, m, K, d, out_hw=(crop_size, crop_size),
                                                  margin=margin))
    return crop, jax.jit(matches_to_points)


def _u8(x) -> np.ndarray:
    return np.clip(np.round(np.asarray(x)), 0, 255).astype(np.uint8)


def pair_correspondences(spec, cfg: CorrespondenceConfig, seed: int, index: int,
                         mesh=None) -> dict:
    """One pair's sample (module docstring): ``src, dst [N, 3]`` float32 metres, ``valid,
    labels [N]`` bool, ``T [4, 4]`` float32, ``noisy`` bool, ``sift_ratio``, ``angle_deg``,
    ``num_valid``, ``pair_index``. ``seed`` and ``index`` seed this pair's draws (depth noise
    or not, the SIFT ratio, the depth errors)."""
    from singref6d_jax.data.depth_noise import corrupt_pair, parse_depth_noise
    from singref6d_jax.evaluate.pairs import render_spec
    from singref6d_jax.matching.sift import SiftConfig, sift_match

    q, r, _ = render_spec(spec, cfg.hw, mesh)
    rng = np.random.default_rng([int(seed), int(index), 7])
    noisy = bool(rng.random() < cfg.noisy_fraction)
    ratio = float(cfg.sift_ratios[int(rng.integers(len(cfg.sift_ratios)))])
    qd, rd = q.depth, r.depth
    if noisy:
        qd, rd, _, _ = corrupt_pair(parse_depth_noise(cfg.depth_noise), qd, rd, seed=seed,
                                    pair=index)
    crop, backproject = _programs(cfg.crop_size, cfg.crop_margin)
    cq = crop(q.rgb, q.mask, q.K, qd)
    cr = crop(r.rgb, r.mask, r.K, rd)
    m = sift_match(_u8(cq.rgb), _u8(cr.rgb), np.asarray(cq.mask), np.asarray(cr.mask),
                   SiftConfig(num_slots=cfg.num_slots, ratio=ratio,
                              nfeatures=cfg.sift_nfeatures))
    src, dst, ok = (np.asarray(a) for a in backproject(m, cq.depth, cr.depth, cq.K, cr.K))
    T = (r.T_m2c.astype(np.float64) @ np.linalg.inv(q.T_m2c.astype(np.float64))
         ).astype(np.float32)
    src = np.where(ok[:, None], src, 0.0).astype(np.float32)
    dst = np.where(ok[:, None], dst, 0.0).astype(np.float32)
    labels = np.asarray(gt_labels(T, src, dst, ok, cfg.inlier_threshold_m))
    return {"src": src, "dst": dst, "valid": ok.astype(bool), "labels": labels, "T": T,
            "noisy": noisy, "sift_ratio": np.float32(ratio),
            "angle_deg": np.float32(spec.angle_deg), "num_valid": np.int32(ok.sum()),
            "pair_index": np.int32(index)}


def _work(job):
    """A worker's chunk: ``(specs, cfg, seed, first index)`` -> list of samples."""
    specs, cfg, seed, first = job
    import cv2

    cv2.setNumThreads(1)
    meshes: dict = {}
    from singref6d_jax.data.synthetic import make_object

    out = []
    for i, s in enumerate(specs):
        if s.kind not in meshes:
            meshes[s.kind] = make_object(s.kind)
        out.append(pair_correspondences(s, cfg, seed, first + i, meshes[s.kind]))
    return out


def make_split(n_pairs: int, cfg: CorrespondenceConfig, seed: int, *, workers: int = 1,
               chunk: int = 16, progress: bool = False) -> tuple[dict, dict]:
    """``(arrays, stats)`` of the ``n_pairs`` pairs of ``seed``: ``arrays[k]`` stacks the
    kept samples (keys :data:`SAMPLE_KEYS`), ``stats`` counts pairs, kept samples, skipped
    ones, noisy ones and the inlier ratio. ``workers > 1`` renders in that many spawned
    processes (same result)."""
    specs = pair_specs(n_pairs, seed)
    jobs = [(specs[i:i + chunk], cfg, int(seed), i) for i in range(0, len(specs), chunk)]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(specs), desc=f"pairs (seed {seed})", dynamic_ncols=True)
    samples = []
    if workers > 1:
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(int(workers), mp_context=ctx) as ex:
            for res in ex.map(_work, jobs):
                samples.extend(res)
                if bar is not None:
                    bar.update(len(res))
    else:
        for job in jobs:
            res = _work(job)
            samples.extend(res)
            if bar is not None:
                bar.update(len(res))
    if bar is not None:
        bar.close()
    kept = [s for s in samples if int(s["num_valid"]) >= cfg.min_matches]
    if not kept:
        raise ValueError(f"no pair of seed {seed} has {cfg.min_matches} correspondences "
                         f"(of {n_pairs}); render more pairs or lower min_matches")
    arrays = {k: np.stack([np.asarray(s[k]) for s in kept]) for k in SAMPLE_KEYS}
    nv = arrays["num_valid"].astype(np.int64)
    stats = {"pairs": int(n_pairs), "samples": len(kept),
             "skipped_few_matches": len(samples) - len(kept),
             "noisy": int(arrays["noisy"].sum()),
             "matches_mean": float(nv.mean()), "matches_median": float(np.median(nv)),
             "truncated_at_num_slots": int((nv >= cfg.num_slots).sum()),
             "inlier_ratio": float(arrays["labels"].sum() / max(int(nv.sum()), 1)),
             "inlier_ratio_exact": _ratio(arrays, False),
             "inlier_ratio_noisy": _ratio(arrays, True),
             "pairs_with_3_inliers": float((arrays["labels"].sum(-1) >= 3).mean())}
    return arrays, stats


def _ratio(arrays, noisy: bool):
    sel = arrays["noisy"] == noisy
    n = int(arrays["num_valid"][sel].sum())
    return float(arrays["labels"][sel].sum() / n) if n else None


def make_dataset(n_train: int, n_val: int, cfg: CorrespondenceConfig = CorrespondenceConfig(),
                 *, train_seed: int = TRAIN_SEED, val_seed: int = VAL_SEED, workers: int = 1,
                 progress: bool = False) -> dict:
    """``{"train": arrays, "val": arrays, "meta": {...}}`` (:func:`make_split` per split;
    ``n_val = 0`` gives no ``"val"``)."""
    if int(train_seed) == int(val_seed):
        raise ValueError(f"val_seed: got {val_seed}, expected a seed other than train_seed")
    out, stats = {}, {}
    for name, n, seed in (("train", n_train, train_seed), ("val", n_val, val_seed)):
        if n:
            out[name], stats[name] = make_split(n, cfg, seed, workers=workers,
                                                progress=progress)
    out["meta"] = {"format": _FORMAT, "version": 1, "config": cfg.to_dict(),
                   "seeds": {"train": int(train_seed), "val": int(val_seed)},
                   "requested": {"train": int(n_train), "val": int(n_val)},
                   "stats": stats}
    return out


def save_dataset(path, data: Mapping) -> Path:
    """Write :func:`make_dataset`'s result to one ``.npz`` (temporary file, renamed)."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    flat = {f"{split}/{k}": np.asarray(v) for split, arrays in data.items() if split != "meta"
            for k, v in arrays.items()}
    flat["meta"] = np.array(json.dumps(dict(data["meta"]), sort_keys=True))
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **flat)
    os.replace(tmp, path)
    return path


def load_dataset(path) -> dict:
    """Read a :func:`save_dataset` file: ``{"train": arrays, "val": arrays (if any),
    "meta": dict}``; a file of another kind or with missing arrays raises ``ValueError``
    naming it."""
    path = Path(path)
    with np.load(path, allow_pickle=False) as z:
        files = set(z.files)
        if "meta" not in files:
            raise ValueError(f"{path}: not a PointDSC correspondence set (no 'meta' array)")
        meta = json.loads(str(z["meta"]))
        if meta.get("format") != _FORMAT:
            raise ValueError(f"{path}: got format {meta.get('format')!r}, expected {_FORMAT!r}")
        out = {"meta": meta}
        for split in ("train", "val"):
            have = {k for k in SAMPLE_KEYS if f"{split}/{k}" in files}
            if not have:
                continue
            missing = sorted(set(SAMPLE_KEYS) - have)
            if missing:
                raise ValueError(f"{path}: split {split!r} lacks arrays {missing}")
            out[split] = {k: z[f"{split}/{k}"] for k in SAMPLE_KEYS}
    if "train" not in out:
        raise ValueError(f"{path}: no 'train' split")
    return out


def dataset_id(data: Mapping) -> str:
    """A short fingerprint of a dataset's arrays (the resume check: a checkpoint continues
    on the data it was trained on)."""
    h = hashlib.sha1()
    for split in ("train", "val"):
        for k in SAMPLE_KEYS:
            if split in data:
                a = np.ascontiguousarray(data[split][k])
                h.update(f"{split}/{k}{a.shape}{a.dtype}".encode())
                h.update(a.tobytes())
    return h.hexdigest()[:16]


# ------------------------------------------------------------------------ augmentation

def _axis_rotations(angles):
    """``(Rx, Ry, Rz)`` ``[..., 3, 3]`` of ``angles [..., 3]`` (the official matrices)."""
    import jax.numpy as jnp

    c, s = jnp.cos(angles), jnp.sin(angles)
    o, z = jnp.ones_like(c[..., 0]), jnp.zeros_like(c[..., 0])

    def m(rows):
        return jnp.stack([jnp.stack(r, -1) for r in rows], -2)

    Rx = m([[o, z, z], [z, c[..., 0], -s[..., 0]], [z, s[..., 0], c[..., 0]]])
    Ry = m([[c[..., 1], z, s[..., 1]], [z, o, z], [-s[..., 1], z, c[..., 1]]])
    Rz = m([[c[..., 2], -s[..., 2], z], [s[..., 2], c[..., 2], z], [z, z, o]])
    return Rx, Ry, Rz


def random_rotation(key, batch: int, rotation: float = 1.0, axes: int = 3):
    """``[batch, 3, 3]`` rotations as the official ``rotation_matrix(axes, rotation)``."""
    import jax
    import jax.numpy as jnp

    k1, k2 = jax.random.split(key)
    ang = jax.random.uniform(k1, (batch, 3)) * np.float32(2 * math.pi * rotation)
    Rx, Ry, Rz = _axis_rotations(ang)
    if axes == 0:
        return jnp.broadcast_to(jnp.eye(3), (batch, 3, 3))
    if axes == 1:
        pick = jax.random.randint(k2, (batch,), 0, 3)
        return jnp.where((pick == 0)[:, None, None], Rx, jnp.where((pick == 1)[:, None, None],
                                                                   Ry, Rz))
    return Rx @ Ry @ Rz


def _inverse(T):
    import jax.numpy as jnp

    R = jnp.swapaxes(T[..., :3, :3], -1, -2)
    t = -jnp.einsum("...ij,...j->...i", R, T[..., :3, 3])
    return T.at[..., :3, :3].set(R).at[..., :3, 3].set(t)


def _outliers(key, src, dst, valid, fraction):
    """Fill ``floor(fraction * n_valid)`` padded slots per pair with Gaussian points around
    each side's valid points; returns ``(src, dst, valid)``."""
    import jax
    import jax.numpy as jnp

    w = valid[..., None].astype(jnp.float32)
    n = jnp.maximum(jnp.sum(w, 1, keepdims=True), 1.0)
    ks, kd = jax.random.split(key)
    out = []
    for k, p in ((ks, src), (kd, dst)):
        mu = jnp.sum(p * w, 1, keepdims=True) / n
        sd = jnp.sqrt(jnp.sum(jnp.square(p - mu) * w, 1, keepdims=True) / n)
        out.append(mu + sd * jax.random.normal(k, p.shape))
    nv = jnp.sum(valid, -1)
    n_out = jnp.floor(np.float32(fraction) * nv).astype(jnp.int32)
    rank = jnp.cumsum(~valid, -1) - 1
    add = ~valid & (rank < n_out[:, None])
    return (jnp.where(add[..., None], out[0], src), jnp.where(add[..., None], out[1], dst),
            valid | add)


def augment(key, batch: Mapping, cfg: AugmentConfig) -> dict:
    """The official augmentation of a batch (``src, dst [B, N, 3]`` metres, ``valid [B, N]``,
    ``T [B, 4, 4]``; module docstring); returns the same keys (other keys passed through).
    Padded slots stay zero (and invalid, unless outliers are injected into them)."""
    import jax
    import jax.numpy as jnp

    src, dst = jnp.asarray(batch["src"], jnp.float32), jnp.asarray(batch["dst"], jnp.float32)
    valid, T = jnp.asarray(batch["valid"], bool), jnp.asarray(batch["T"], jnp.float32)
    B = src.shape[0]
    k_swap, k_js, k_jd, k_rot, k_tr, k_out = jax.random.split(key, 6)
    if cfg.swap:
        sw = jax.random.bernoulli(k_swap, 0.5, (B,))
        src, dst = (jnp.where(sw[:, None, None], dst, src), jnp.where(sw[:, None, None], src, dst))
        T = jnp.where(sw[:, None, None], _inverse(T), T)
    if cfg.jitter > 0:
        j = np.float32(cfg.jitter)
        src = src + jax.random.uniform(k_js, src.shape) * j
        dst = dst + jax.random.uniform(k_jd, dst.shape) * j
    R = random_rotation(k_rot, B, cfg.rotation, cfg.axes)
    t = jax.random.uniform(k_tr, (B, 3)) * np.float32(cfg.translation)
    A = jnp.broadcast_to(jnp.eye(4), (B, 4, 4)).at[:, :3, :3].set(R).at[:, :3, 3].set(t)
    dst = jnp.einsum("bij,bnj->bni", R, dst) + t[:, None, :]
    T = A @ T
    if cfg.outlier_fraction > 0:
        src, dst, valid = _outliers(k_out, src, dst, valid, cfg.outlier_fraction)
    src = jnp.where(valid[..., None], src, 0.0)
    dst = jnp.where(valid[..., None], dst, 0.0)
    return {**dict(batch), "src": src, "dst": dst, "valid": valid, "T": T}
