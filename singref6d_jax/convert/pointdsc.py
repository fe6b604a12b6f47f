"""PointDSC weights: the official ``model_best.pkl`` (a PyTorch ``state_dict``) -> our variables.

Usage: ``singref6d weights convert model_best.pkl [--out pointdsc.npz]`` (or
:func:`convert_checkpoint`), optionally with the release's ``config.json`` beside it (or
given), whose test settings (``num_iterations``, ``ratio``, ``k``, ``inlier_threshold``,
``sigma_d``) go into the sidecar.

The architecture is read from the state dict: ``in_dim`` and ``num_channels`` from
``encoder.layer0.weight [C, in_dim, 1]``, ``num_layers`` from the ``PointCN_layer_i``
blocks. Name map (official -> ours; 1x1 ``Conv1d`` weight ``[O, I, 1]`` -> kernel ``[I, O]``):

==================================================  =============================================
``sigma``                                           ``params/sigma``
``sigma_spat``                                      ``sigma_d`` of the config (checked against
                                                    ``config.json`` when given)
``encoder.layer0``                                  ``params/encoder/layer0``
``encoder.blocks.PointCN_layer_i.0`` / ``.1``       ``encoder/pointcn_i/conv`` / ``bn``
``encoder.blocks.NonLocal_layer_i.projection_q|k|v``  ``encoder/nonlocal_i/q|k|v``
``...NonLocal_layer_i.fc_message.0|3|6``            ``encoder/nonlocal_i/message_0|1|2``
``...NonLocal_layer_i.fc_message.1|4``              ``encoder/nonlocal_i/message_bn_0|1``
``classification.0|2|4``                            ``params/classification/fc_0|1|2``
==================================================  =============================================

BatchNorm ``weight``/``bias`` -> ``params/.../scale``/``bias``, ``running_mean``/``running_var``
-> ``batch_stats/.../mean``/``var`` (kept unfolded, so the converted weights also train);
``num_batches_tracked`` is ignored. Any other missing, unexpected or mis-shaped key raises
:class:`~singref6d_jax.checkpoint.CheckpointMismatchError` naming it.

Settings not in the release: ``nms_radius`` = ``inlier_threshold`` (the official test
script's choice), ``refine_threshold`` = 0.1 if ``inlier_threshold == 0.1`` else 1.2 (the
official post-refinement's rule), and ``input_scale`` = ``inlier_threshold / 0.01`` (the
release's inlier threshold becomes 1 cm on our objects: 10 for 3DMatch, 60 for KITTI).
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Mapping, Optional

import numpy as np

from singref6d_jax.checkpoint import (CheckpointMismatchError, check_exact_keys, shape_tree,
                                      unflatten_tree)
from singref6d_jax.convert.common import read_torch_state_dict
from singref6d_jax.models.pointdsc import CHECKPOINT_KIND, PointDSCConfig, param_shapes, save

__all__ = ["KIND", "convert_state_dict", "convert_checkpoint", "config_from_release",
           "torch_name"]

KIND = CHECKPOINT_KIND
_IGNORED = re.compile(r"(^|\.)num_batches_tracked$")
_RELEASE_KEYS = ("in_dim", "num_layers", "num_channels", "num_iterations", "ratio", "k",
                 "inlier_threshold", "sigma_d")


def _bn(ours: str, theirs: str) -> dict:
    return {f"params/{ours}/scale": f"{theirs}.weight", f"params/{ours}/bias": f"{theirs}.bias",
            f"batch_stats/{ours}/mean": f"{theirs}.running_mean",
            f"batch_stats/{ours}/var": f"{theirs}.running_var"}


def _dense(ours: str, theirs: str) -> dict:
    return {f"params/{ours}/kernel": f"{theirs}.weight", f"params/{ours}/bias": f"{theirs}.bias"}


def torch_name(num_layers: int) -> dict[str, str]:
    """``{our flat name: official state-dict name}`` for ``num_layers`` blocks."""
    m = {"params/sigma": "sigma", **_dense("encoder/layer0", "encoder.layer0")}
    for i in range(num_layers):
        pc, nl = f"encoder.blocks.PointCN_layer_{i}", f"encoder.blocks.NonLocal_layer_{i}"
        m.update(_dense(f"encoder/pointcn_{i}/conv", f"{pc}.0"))
        m.update(_bn(f"encoder/pointcn_{i}/bn", f"{pc}.1"))
        for x in "qkv":
            m.update(_dense(f"encoder/nonlocal_{i}/{x}", f"{nl}.projection_{x}"))
        for j, t in enumerate((0, 3, 6)):
            m.update(_dense(f"encoder/nonlocal_{i}/message_{j}", f"{nl}.fc_message.{t}"))
        for j, t in enumerate((1, 4)):
            m.update(_bn(f"encoder/nonlocal_{i}/message_bn_{j}", f"{nl}.fc_message.{t}"))
    for j, t in enumerate((0, 2, 4)):
        m.update(_dense(f"classification/fc_{j}", f"classification.{t}"))
    return m


def _architecture(sd: Mapping[str, np.ndarray], where: str) -> tuple[int, int, int]:
    w = sd.get("encoder.layer0.weight")
    if w is None or np.ndim(w) != 3:
        raise CheckpointMismatchError(
            f"{where}: no encoder.layer0.weight [C, in_dim, 1]: not a PointDSC state dict "
            f"(first keys: {sorted(sd)[:4]})")
    layers = {int(m.group(1)) for k in sd
              if (m := re.match(r"encoder\.blocks\.PointCN_layer_(\d+)\.", k))}
    if not layers or layers != set(range(len(layers))):
        raise CheckpointMismatchError(f"{where}: PointCN blocks {sorted(layers)}, expected "
                                      "0..L-1")
    return int(w.shape[1]), len(layers), int(w.shape[0])


def config_from_release(release: Optional[Mapping], sigma_spat: Optional[float],
                        arch: tuple[int, int, int], where: str = "config.json") -> PointDSCConfig:
    """Our config from the architecture, the state dict's ``sigma_spat`` and the release's
    ``config.json`` settings (``release``; ``None``: the 3DMatch release's defaults)."""
    in_dim, layers, ch = arch
    rel = dict(release or {})
    for key, got in (("in_dim", in_dim), ("num_layers", layers), ("num_channels", ch)):
        if key in rel and int(rel[key]) != got:
            raise CheckpointMismatchError(f"{where}: {key} {rel[key]}, but the weights have {got}")
    sigma_d = float(rel.get("sigma_d", sigma_spat if sigma_spat is not None else 0.1))
    if sigma_spat is not None and not np.isclose(sigma_d, sigma_spat, rtol=1e-5):
        raise CheckpointMismatchError(f"{where}: sigma_d {sigma_d}, but the weights' sigma_spat "
                                      f"is {sigma_spat}")
    thr = float(rel.get("inlier_threshold", 0.1))
    return PointDSCConfig(
        in_dim=in_dim, num_layers=layers, num_channels=ch,
        num_iterations=int(rel.get("num_iterations", 10)), ratio=float(rel.get("ratio", 0.1)),
        k=int(rel.get("k", 40)), inlier_threshold=thr, sigma_d=sigma_d, nms_radius=thr,
        refine_threshold=0.1 if thr == 0.1 else 1.2, input_scale=thr / 0.01)


def convert_state_dict(sd: Mapping[str, np.ndarray], release: Optional[Mapping] = None,
                       where: str = "state dict") -> tuple[dict, PointDSCConfig]:
    """``(flat variables {"params/...": array}, cfg)`` from an official state dict (strict)."""
    sd = {k[len("module."):] if k.startswith("module.") else k: np.asarray(v)
          for k, v in sd.items() if not _IGNORED.search(k)}
    arch = _architecture(sd, where)
    spat = sd.pop("sigma_spat", None)
    cfg = config_from_release(release, None if spat is None else float(np.ravel(spat)[0]),
                              arch, where)
    names = torch_name(cfg.num_layers)
    expected = param_shapes(cfg)
    theirs = set(names.values())
    unexpected = sorted(set(sd) - theirs)
    missing = sorted(theirs - set(sd))
    if unexpected or missing:
        raise CheckpointMismatchError(f"{where}: missing keys {missing[:8]}, unexpected keys "
                                      f"{unexpected[:8]} (PointDSC {cfg.arch})")
    flat = {}
    for ours, t in names.items():
        a = np.asarray(sd[t], np.float64)
        if ours.endswith("kernel"):
            if a.ndim != 3 or a.shape[2] != 1:
                raise CheckpointMismatchError(f"{where}: {t} has shape {a.shape}, expected a 1x1 "
                                              "Conv1d weight [O, I, 1]")
            a = a[:, :, 0].T
        flat[ours] = a.astype(np.float32)
    check_exact_keys(expected, shape_tree(unflatten_tree(flat)), f"PointDSC ({where})")
    return flat, cfg


def _release_json(src: Path, config_json) -> tuple[Optional[dict], Optional[Path]]:
    """The release settings: ``config_json`` if given, else a ``config.json`` in the
    checkpoint's folder or its parent (the release layout ``snapshot/X/models/*.pkl``)."""
    if config_json is None:
        for cand in (src.parent / "config.json", src.parent.parent / "config.json"):
            if cand.is_file():
                config_json = cand
                break
    if config_json is None:
        return None, None
    p = Path(config_json)
    try:
        rel = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"config_json: {p}: cannot be read as the release's config.json "
                         f"({type(e).__name__}: {e})") from None
    if not isinstance(rel, dict):
        raise ValueError(f"config_json: {p}: got a {type(rel).__name__}, expected an object")
    return {k: rel[k] for k in _RELEASE_KEYS if k in rel}, p


def convert_checkpoint(src, out, config_json=None):
    """Convert the official ``src`` (``.pkl``/``.pth``) into ``out`` (``.npz`` + ``.json``).
    Returns ``(npz path, json path, cfg)``."""
    src = Path(src)
    sd = read_torch_state_dict(src)
    release, rel_path = _release_json(src, config_json)
    flat, cfg = convert_state_dict(sd, release, where=str(src))
    extra = {"source": src.name, "release_config": None if rel_path is None else str(rel_path)}
    npz, side = save(out, unflatten_tree(flat), cfg, extra=extra)
    return npz, side, cfg
