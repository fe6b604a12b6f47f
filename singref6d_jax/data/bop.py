"""BOP-format datasets (e.g. Toyota-Light ``tyol``), converted to metres.

Layout (https://github.com/thodan/bop_toolkit/blob/master/docs/bop_datasets_format.md)::

    ROOT/models/models_info.json            {obj_id: {diameter (mm), symmetries_*}}
    ROOT/models/obj_{obj_id:06d}.ply        mesh in millimetres
    ROOT/{split}/{scene_id:06d}/scene_camera.json   {im_id: {cam_K (9, row-major),
                                                      depth_scale (depth * scale = mm)}}
    ROOT/{split}/{scene_id:06d}/scene_gt.json       {im_id: [{obj_id, cam_R_m2c (9),
                                                      cam_t_m2c (3, mm)}, ...]}
    ROOT/{split}/{scene_id:06d}/scene_gt_info.json  {im_id: [{visib_fract, bbox_visib,
                                                      ...}, ...]}   (optional)
    ROOT/{split}/{scene_id:06d}/rgb/{im_id:06d}.png|.jpg
    ROOT/{split}/{scene_id:06d}/depth/{im_id:06d}.png           uint16
    ROOT/{split}/{scene_id:06d}/mask_visib/{im_id:06d}_{gt_id:06d}.png

Everything is checked while indexing (files exist, fields present and well-formed, object
ids known to ``models_info.json``); errors name the file and the field. Images present in
``rgb/`` without an entry in ``scene_gt.json`` are counted in ``counts`` (not indexed).
Toyota-Light: each scene has its own lighting, so "different scene" = "different lighting"
for the pair builder.
"""

from __future__ import annotations

import json
import os
from typing import Sequence

import numpy as np

from singref6d_jax.data.base import (DatasetError, Frame, FrameRecord, InstanceRecord,
                                     MissingFileError, ObjectInfo, build_frame,
                                     check_rotation, read_depth_raw, read_mask, read_rgb,
                                     require_file)

__all__ = ["BOPDataset", "load_models_info"]

_IMG_EXT = (".png", ".jpg", ".jpeg", ".tif")


def _load_json(path: str, what: str):
    require_file(path, what)
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: invalid JSON ({e})") from None


def _int_key(k, path: str, what: str) -> int:
    try:
        return int(k)
    except (TypeError, ValueError):
        raise DatasetError(f"{path}: key {k!r} is not an integer {what}") from None


def _numbers(v, n: int, path: str, field: str) -> np.ndarray:
    try:
        a = np.asarray(v, np.float64).reshape(-1)
    except (TypeError, ValueError):
        a = None
    if a is None or a.size != n or not np.all(np.isfinite(a)):
        raise DatasetError(f"{path}: field {field}: got {v!r:.80}, expected {n} finite numbers")
    return a


def load_models_info(models_dir: str) -> dict[int, ObjectInfo]:
    """Parse ``models_info.json`` (mm) into :class:`ObjectInfo` (metres) per object id."""
    path = os.path.join(models_dir, "models_info.json")
    info = _load_json(path, "BOP models_info.json")
    if not isinstance(info, dict):
        raise DatasetError(f"{path}: expected a JSON object keyed by obj_id")
    out = {}
    for k, v in info.items():
        oid = _int_key(k, path, "obj_id")
        where = f"obj_id {oid}"
        if not isinstance(v, dict) or "diameter" not in v:
            raise DatasetError(f"{path}: {where}: missing field 'diameter'")
        diam = float(_numbers(v["diameter"], 1, path, f"{where} diameter")[0]) / 1000.0
        if diam <= 0:
            raise DatasetError(f"{path}: {where}: diameter {diam * 1000} mm, expected > 0")
        disc = []
        for j, s in enumerate(v.get("symmetries_discrete", [])):
            M = _numbers(s, 16, path, f"{where} symmetries_discrete[{j}]").reshape(4, 4).copy()
            M[:3, :3] = check_rotation(M[:3, :3], f"{path}: {where} symmetries_discrete[{j}]")
            M[:3, 3] /= 1000.0
            disc.append(M)
        cont = []
        for j, s in enumerate(v.get("symmetries_continuous", [])):
            if not isinstance(s, dict) or "axis" not in s or "offset" not in s:
                raise DatasetError(f"{path}: {where}: symmetries_continuous[{j}] needs "
                                   "fields 'axis' and 'offset'")
            axis = _numbers(s["axis"], 3, path, f"{where} symmetries_continuous[{j}].axis")
            off = _numbers(s["offset"], 3, path, f"{where} symmetries_continuous[{j}].offset")
            if np.linalg.norm(axis) < 1e-12:
                raise DatasetError(f"{path}: {where}: symmetries_continuous[{j}].axis is zero")
            cont.append({"axis": axis.tolist(), "offset": (off / 1000.0).tolist()})
        out[oid] = ObjectInfo(obj_id=oid, diameter=diam, symmetries_discrete=tuple(disc),
                              symmetries_continuous=tuple(cont),
                              mesh_path=os.path.join(models_dir, f"obj_{oid:06d}.ply"),
                              mesh_scale=0.001)
    return out


class BOPDataset:
    """Index of one split of a BOP dataset.

    Args:
      root: dataset directory (holding ``models/`` and ``{split}/``).
      split: split directory name (``"test"``, ``"train_pbr"``, ...).
      models_dir: directory with ``models_info.json`` and the PLYs, relative to ``root``
        (``"models"``; BOP's subsampled ``"models_eval"`` for MSSD/MSPD points).
      scene_ids: restrict to these scenes (default: every numeric directory).
      require_masks: require ``mask_visib`` files for every instance (if False, missing
        ones are counted in ``counts["instances_without_mask"]``).
    Attributes:
      records: list of :class:`FrameRecord` (sorted by scene, image).
      objects: ``{obj_id: ObjectInfo}`` (metres).
      counts: frames, instances, scenes, images without annotations, ...
    """

    name = "bop"

    def __init__(self, root: str, split: str = "test", *, models_dir: str = "models",
                 scene_ids: Sequence[int] | None = None, require_masks: bool = True):
        self.root = os.fspath(root)
        require_file(self.root, "BOP dataset root")
        self.split_dir = os.path.join(self.root, split)
        require_file(self.split_dir, f"BOP split {split!r}")
        self.objects = load_models_info(os.path.join(self.root, models_dir))
        found = sorted(int(d) for d in os.listdir(self.split_dir)
                       if d.isdigit() and os.path.isdir(os.path.join(self.split_dir, d)))
        if scene_ids is None:
            scenes = found
        else:
            scenes = sorted(int(s) for s in scene_ids)
            missing = [s for s in scenes if s not in found]
            if missing:
                raise MissingFileError(
                    f"scene_ids: scenes {missing} missing under {self.split_dir} "
                    f"(found {found})")
        if not scenes:
            raise MissingFileError(f"{self.split_dir}: no scene directories (000000, ...)")
        self.counts = {"scenes": 0, "frames": 0, "instances": 0, "frames_without_instances":
                       0, "images_without_annotations": 0, "scenes_without_gt_info": 0,
                       "instances_without_mask": 0}
        self.records: list[FrameRecord] = []
        for sid in scenes:
            self._index_scene(sid, require_masks)
        self.counts["scenes"] = len(scenes)

    # ----------------------------------------------------------------- indexing
    def _index_scene(self, sid: int, require_masks: bool) -> None:
        sdir = os.path.join(self.split_dir, f"{sid:06d}")
        p_cam = os.path.join(sdir, "scene_camera.json")
        p_gt = os.path.join(sdir, "scene_gt.json")
        p_info = os.path.join(sdir, "scene_gt_info.json")
        cams = _load_json(p_cam, f"scene {sid} camera file")
        gts = _load_json(p_gt, f"scene {sid} ground-truth file")
        infos = _load_json(p_info, "") if os.path.exists(p_info) else None
        if infos is None:
            self.counts["scenes_without_gt_info"] += 1
        for p, obj in ((p_cam, cams), (p_gt, gts), (p_info, infos)):
            if obj is not None and not isinstance(obj, dict):
                raise DatasetError(f"{p}: expected a JSON object keyed by im_id")
        cams = {_int_key(k, p_cam, "im_id"): v for k, v in cams.items()}
        gts = {_int_key(k, p_gt, "im_id"): v for k, v in gts.items()}
        if infos is not None:
            infos = {_int_key(k, p_info, "im_id"): v for k, v in infos.items()}
        rgb_dir = os.path.join(sdir, "rgb")
        if not os.path.isdir(rgb_dir) and os.path.isdir(os.path.join(sdir, "gray")):
            rgb_dir = os.path.join(sdir, "gray")
        require_file(rgb_dir, f"scene {sid} rgb directory")
        depth_dir = require_file(os.path.join(sdir, "depth"), f"scene {sid} depth directory")
        rgb_files = {}
        for fn in os.listdir(rgb_dir):
            stem, ext = os.path.splitext(fn)
            if ext.lower() in _IMG_EXT and stem.isdigit():
                rgb_files[int(stem)] = os.path.join(rgb_dir, fn)
        self.counts["images_without_annotations"] += len(set(rgb_files) - set(gts))
        for im in sorted(gts):
            where = f"im_id {im}"
            if im not in cams:
                raise DatasetError(f"{p_cam}: {where}: missing (listed in {p_gt})")
            cam = cams[im]
            if not isinstance(cam, dict):
                raise DatasetError(f"{p_cam}: {where}: expected an object with cam_K")
            for fld in ("cam_K", "depth_scale"):
                if fld not in cam:
                    raise DatasetError(f"{p_cam}: {where}: missing field {fld!r}")
            K = _numbers(cam["cam_K"], 9, p_cam, f"{where} cam_K").reshape(3, 3)
            if abs(K[0, 0] * K[1, 1]) < 1e-12 or abs(K[2, 2] - 1) > 1e-6:
                raise DatasetError(f"{p_cam}: {where}: cam_K {K.tolist()} is not a valid "
                                   "intrinsic matrix")
            dscale = float(_numbers(cam["depth_scale"], 1, p_cam, f"{where} depth_scale")[0])
            if dscale <= 0:
                raise DatasetError(f"{p_cam}: {where}: depth_scale {dscale}, expected > 0")
            if im not in rgb_files:
                raise MissingFileError(f"{rgb_dir}: missing image {im:06d}.png/.jpg for "
                                       f"{where} listed in {p_gt}")
            dpath = os.path.join(depth_dir, f"{im:06d}.png")
            if not os.path.exists(dpath):
                raise MissingFileError(f"{dpath}: missing depth image for {where} in {p_gt}")
            anns = gts[im]
            if not isinstance(anns, list):
                raise DatasetError(f"{p_gt}: {where}: expected a list of annotations")
            info = None
            if infos is not None:
                if im not in infos:
                    raise DatasetError(f"{p_info}: {where}: missing (listed in {p_gt})")
                info = infos[im]
                if not isinstance(info, list) or len(info) != len(anns):
                    got = len(info) if isinstance(info, list) else type(info).__name__
                    raise DatasetError(f"{p_info}: {where}: got {got} entries, expected "
                                       f"{len(anns)} like {p_gt}")
            insts = []
            for g, a in enumerate(anns):
                gw = f"{where} gt {g}"
                if not isinstance(a, dict):
                    raise DatasetError(f"{p_gt}: {gw}: expected an object")
                for fld in ("obj_id", "cam_R_m2c", "cam_t_m2c"):
                    if fld not in a:
                        raise DatasetError(f"{p_gt}: {gw}: missing field {fld!r}")
                oid = a["obj_id"]
                if not isinstance(oid, int) or isinstance(oid, bool):
                    raise DatasetError(f"{p_gt}: {gw}: obj_id {oid!r} is not an integer")
                if oid not in self.objects:
                    raise DatasetError(f"{p_gt}: {gw}: unknown obj_id {oid} (models_info.json "
                                       f"lists {sorted(self.objects)})")
                R = check_rotation(_numbers(a["cam_R_m2c"], 9, p_gt, f"{gw} cam_R_m2c")
                                   .reshape(3, 3), f"{p_gt}: {gw} cam_R_m2c")
                t = _numbers(a["cam_t_m2c"], 3, p_gt, f"{gw} cam_t_m2c") / 1000.0
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = R, t
                vf, ex = None, {}
                if info is not None:
                    e = info[g]
                    if not isinstance(e, dict) or "visib_fract" not in e:
                        raise DatasetError(f"{p_info}: {gw}: missing field 'visib_fract'")
                    vf = float(_numbers(e["visib_fract"], 1, p_info, f"{gw} visib_fract")[0])
                    if "bbox_visib" in e:
                        ex["bbox_visib"] = _numbers(e["bbox_visib"], 4, p_info,
                                                    f"{gw} bbox_visib").astype(int).tolist()
                mpath = os.path.join(sdir, "mask_visib", f"{im:06d}_{g:06d}.png")
                if not os.path.exists(mpath):
                    if require_masks:
                        raise MissingFileError(f"{mpath}: missing visible mask for {gw} in "
                                               f"{p_gt}")
                    self.counts["instances_without_mask"] += 1
                insts.append(InstanceRecord(obj_id=oid, gt_id=g, T_m2c=T.astype(np.float32),
                                            mask_path=mpath, visib_fract=vf, extras=ex))
            if not insts:
                self.counts["frames_without_instances"] += 1
            self.counts["instances"] += len(insts)
            self.records.append(FrameRecord(
                dataset=self.name, scene_id=sid, im_id=im, rgb_path=rgb_files[im],
                depth_path=dpath, depth_scale_m=dscale / 1000.0, K=K.astype(np.float32),
                instances=tuple(insts)))
        self.counts["frames"] = len(self.records)

    # ------------------------------------------------------------------ loading
    def load_depth(self, record: FrameRecord) -> np.ndarray:
        """float32 ``[H, W]`` depth in metres (0 = invalid)."""
        raw = read_depth_raw(record.depth_path)
        if raw.ndim != 2:
            raise DatasetError(f"{record.depth_path}: depth image has shape {raw.shape}, "
                               "expected a single-channel [H, W] image")
        return (raw.astype(np.float64) * record.depth_scale_m).astype(np.float32)

    def load(self, record: FrameRecord) -> Frame:
        """Pixels of ``record``. An instance whose mask file is missing (possible only with
        ``require_masks=False``) gets an all-False mask and its ``gt_id`` is listed in
        ``frame.extras["missing_masks"]``."""
        rgb = read_rgb(record.rgb_path)
        depth = self.load_depth(record)
        masks, missing = [], []
        for inst in record.instances:
            if os.path.exists(inst.mask_path):
                m = read_mask(inst.mask_path)
                masks.append((m if m.ndim == 2 else m[..., 0]) > 0)
            else:
                masks.append(np.zeros(depth.shape, bool))
                missing.append(inst.gt_id)
        return build_frame(record, rgb, depth, masks,
                           extras={"missing_masks": missing} if missing else None)

    def __len__(self) -> int:
        return len(self.records)
