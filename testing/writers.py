"""Small datasets written in their real on-disk formats, for loader / evaluation tests.

:func:`write_bop_tree` writes a BOP-format tree (the layout ``bop_toolkit`` reads and
writes): ``models/obj_000001.ply`` (millimetres) + ``models/models_info.json`` and, per scene,
``{split}/{scene:06d}/rgb/*.png|jpg``, ``depth/*.png`` (uint16, ``depth * 1000 /
depth_scale``), ``mask_visib/{im:06d}_000000.png``, ``scene_camera.json`` (``cam_K``,
``depth_scale``), ``scene_gt.json`` (``cam_R_m2c`` row-major, ``cam_t_m2c`` in mm) and
``scene_gt_info.json``. Views are rendered with :func:`singref6d_jax.data.synthetic.render`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import cv2
import numpy as np

from singref6d_jax.data import synthetic as synth

__all__ = ["write_bop_tree"]


def write_bop_tree(root, scenes: Sequence[Sequence[Mapping[str, Any]]], *, hw: tuple[int, int],
                   models_info: Mapping[str, Any], K: Optional[np.ndarray] = None,
                   obj: str = "box", split: str = "test", depth_scale: float = 0.1,
                   rgb_ext: str = ".png", visib_fract: float = 1.0, gray: bool = False,
                   depth_ext: str = ".png", depth_float: bool = False,
                   sensor: Optional[str] = None, cam_model: Optional[Mapping[str, Any]] = None):
    """Write a one-object BOP tree under ``root`` and return the ground truth.

    Args:
      root: the dataset folder (created; ``models/`` must not exist yet).
      scenes: one list per scene (ids 1, 2, ...) of views (image ids 0, 1, ...); each view a
        dict with ``"T"`` (object -> camera ``[4, 4]``, metres) and optional
        :func:`~singref6d_jax.data.synthetic.render` keywords (``background``, ``gain``,
        ``seed``, ``texture``, ...).
      hw: image size ``(H, W)``; K: intrinsics (default ``synth.default_intrinsics(hw)``).
      models_info: the ``models_info.json`` content (keys are object ids as strings; BOP
        units: mm), written as given.
      obj: the synthetic object (``synth.make_object``) exported as ``obj_000001.ply`` in mm
        and rendered as object 1 in every view.
      split: the split folder; depth_scale: BOP's per-image depth scale (mm per unit);
      rgb_ext: ``".png"`` or ``".jpg"``; visib_fract: the ``scene_gt_info`` visible fraction.
      gray: write single-channel images to ``gray/`` (ITODD) instead of ``rgb/``.
      depth_ext: ``".png"`` (uint16) or ``".tif"``; depth_float: write the depth as a float32
        image (TIFF) instead of rounding it to uint16.
      sensor: the BOP24 per-sensor layout (``scene_camera_{sensor}.json``,
        ``rgb_{sensor}/``, ...); cam_model: a BOP24 camera entry written instead of
        ``cam_K``.

    Returns ``(mesh, truth)``: the mesh in metres and ``{(scene_id, im_id): (T float64
    [4, 4] metres, RenderedView)}``.
    """
    root = Path(root)
    K = synth.default_intrinsics(hw) if K is None else np.asarray(K, np.float32)
    mesh = synth.make_object(obj)
    os.makedirs(root / "models")
    mm = mesh.copy()
    mm.vertices = mm.vertices * 1000.0
    mm.export(str(root / "models" / "obj_000001.ply"))
    (root / "models" / "models_info.json").write_text(json.dumps(models_info))
    sfx = "" if sensor is None else f"_{sensor}"
    img_dir, depth_dir, mask_dir = ("gray" if gray else "rgb") + sfx, "depth" + sfx, "mask_visib" + sfx
    truth = {}
    for s, views in enumerate(scenes, start=1):
        sd = root / split / f"{s:06d}"
        for sub in (img_dir, depth_dir, mask_dir):
            os.makedirs(sd / sub)
        cams, gts, infos = {}, {}, {}
        for im, view in enumerate(views):
            opts = dict(view)
            T_given = opts.pop("T")
            T = np.asarray(T_given, np.float64)
            opts.setdefault("seed", 10 * s + im)
            v = synth.render(mesh, T_given, K, hw, **opts)
            img = (cv2.cvtColor(v.rgb, cv2.COLOR_RGB2GRAY) if gray
                   else cv2.cvtColor(v.rgb, cv2.COLOR_RGB2BGR))
            _write(sd / img_dir / f"{im:06d}{rgb_ext}", img)
            raw = v.depth * 1000.0 / depth_scale
            raw = raw.astype(np.float32) if depth_float else np.round(raw).astype(np.uint16)
            _write(sd / depth_dir / f"{im:06d}{depth_ext}", raw)
            _write(sd / mask_dir / f"{im:06d}_000000.png", v.mask.astype(np.uint8) * 255)
            cams[str(im)] = {"depth_scale": depth_scale}
            if cam_model is None:
                cams[str(im)]["cam_K"] = K.astype(float).reshape(-1).tolist()
            else:
                cams[str(im)]["cam_model"] = dict(cam_model)
            gts[str(im)] = [{"obj_id": 1, "cam_R_m2c": T[:3, :3].reshape(-1).tolist(),
                             "cam_t_m2c": (T[:3, 3] * 1000.0).tolist()}]
            infos[str(im)] = [{"bbox_visib": [0, 0, 1, 1], "visib_fract": visib_fract,
                               "px_count_visib": int(v.mask.sum())}]
            truth[(s, im)] = (T, v)
        (sd / f"scene_camera{sfx}.json").write_text(json.dumps(cams))
        (sd / f"scene_gt{sfx}.json").write_text(json.dumps(gts))
        (sd / f"scene_gt_info{sfx}.json").write_text(json.dumps(infos))
    return mesh, truth


def _write(path: Path, img: np.ndarray) -> None:
    if not cv2.imwrite(str(path), img):
        raise OSError(f"{path}: cv2.imwrite failed (expected a writable folder and a "
                      ".png / .jpg / .tif name)")
