"""BOP-format datasets (e.g. Toyota-Light ``tyol``, ITODD, T-LESS), converted to metres.

Layout (bop_toolkit ``docs/bop_datasets_format.md``)::

    ROOT/models/models_info.json            {obj_id: {diameter (mm), symmetries_*}}
    ROOT/models/obj_{obj_id:06d}.ply        mesh in millimetres
    ROOT/{split}/{scene_id:06d}/scene_camera.json   {im_id: {cam_K (9, row-major) or
                                                      cam_model (BOP24), depth_scale
                                                      (depth * scale = mm)}}
    ROOT/{split}/{scene_id:06d}/scene_gt.json       {im_id: [{obj_id, cam_R_m2c (9),
                                                      cam_t_m2c (3, mm)}, ...]}
    ROOT/{split}/{scene_id:06d}/scene_gt_info.json  {im_id: [{visib_fract, bbox_visib,
                                                      ...}, ...]}   (optional)
    ROOT/{split}/{scene_id:06d}/rgb/{im_id:06d}.png|.jpg   (or gray/{im_id:06d}.tif, ITODD)
    ROOT/{split}/{scene_id:06d}/depth/{im_id:06d}.png|.tif  uint16 (or float) raw depth
    ROOT/{split}/{scene_id:06d}/mask_visib/{im_id:06d}_{gt_id:06d}.png

**Variants.** File extensions are taken from the files present (``.png``, ``.jpg``,
``.jpeg``, ``.tif``, ``.tiff``); where one image id has several, the dataset's own
extension (bop_toolkit ``dataset_params``: ITODD gray and depth ``.tif``, otherwise
``.png``) wins. A scene without ``rgb/`` is read from ``gray/``: single-channel images
become 3-channel RGB (the channel repeated) for the pipeline. **Per-sensor layout**
(BOP24: the H3 and industrial datasets): with ``sensor="S"`` the scene files are
``scene_camera_S.json``, ``scene_gt_S.json``, ``scene_gt_info_S.json``, images
``rgb_S/`` (or ``gray_S/``, or ``S/`` as HOT3D names its modality folders), depth
``depth_S/`` and masks ``mask_visib_S/``. A BOP24 ``cam_model`` entry is accepted when it is
a pinhole model (``projection_model_type`` ``Pinhole`` / ``Linear`` /
``CameraModelType.LINEAR``, ``projection_params`` = ``fx, fy, cx, cy``); any other model
(e.g. HOT3D's ``CameraModelType.FISHEYE624``) raises a :class:`DatasetError` naming the file
and the model, as it cannot be represented by a 3x3 ``K``.

**Identity for the BOP results file.** ``dataset_name`` is the dataset folder name
(``ROOT``'s base name, e.g. ``tyol``, ``itodd``) unless given; ``split_name`` /
``split_type`` come from the split folder as bop_toolkit builds it (``{split}[_{type}]``,
e.g. ``test_primesense`` -> ``("test", "primesense")``).

**Object names** (``ObjectInfo.name``): from ``obj_names`` (a ``{obj_id: name}`` mapping or
a JSON file of one) or a ``"name"`` field of the ``models_info.json`` entry; else None.

Everything is checked while indexing (files exist, fields present and well-formed, object
ids known to ``models_info.json``; the JSON entries are parsed by :mod:`.bop_json`, which
the command line shares); errors name the file and the field. Images present in
the image folder without an entry in ``scene_gt.json`` are counted in ``counts`` (not
indexed). Toyota-Light: each scene has its own lighting, so "different scene" = "different
lighting" for the pair builder.
"""

from __future__ import annotations

import os
from typing import Mapping, Sequence

import numpy as np

from singref6d_jax.data import bop_json
from singref6d_jax.data.base import (DatasetError, Frame, FrameRecord, InstanceRecord,
                                     MissingFileError, ObjectInfo, build_frame,
                                     check_rotation, read_depth_raw, read_mask, read_rgb,
                                     require_file)
from singref6d_jax.data.bop_json import PINHOLE_CAM_MODELS

__all__ = ["BOPDataset", "load_models_info", "load_obj_names", "split_folder_parts",
           "camera_matrix", "PINHOLE_CAM_MODELS", "DATASET_EXTENSIONS"]

_IMG_EXT = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
# bop_toolkit dataset_params: the datasets whose images are not .png (the rest: rgb .png,
# or .jpg for PBR renders, which the probe finds). Used to break ties between files.
DATASET_EXTENSIONS = {"itodd": {"gray": ".tif", "depth": ".tif"},
                      "itoddmv": {"gray": ".tif", "depth": ".tif"}}


def _load_json(path: str, what: str):
    require_file(path, what)
    return bop_json.load_json(path, path)


def split_folder_parts(split: str) -> tuple[str, str | None]:
    """``(split, split_type)`` of a BOP split folder name as bop_toolkit composes it
    (``{split}[_{split_type}]``): ``"test"`` -> ``("test", None)``, ``"test_primesense"``
    -> ``("test", "primesense")``, ``"train_pbr"`` -> ``("train", "pbr")``."""
    name = os.path.basename(os.path.normpath(str(split)))
    head, sep, tail = name.partition("_")
    return head, (tail if sep and tail else None)


def load_obj_names(obj_names) -> dict[int, str]:
    """``{obj_id: name}`` from a mapping or a JSON file holding one (keys: integer ids)."""
    if obj_names is None:
        return {}
    where = "obj_names"
    if isinstance(obj_names, (str, os.PathLike)):
        where = os.fspath(obj_names)
        obj_names = _load_json(where, "object name map (obj_names)")
    if not isinstance(obj_names, Mapping):
        raise DatasetError(f"{where}: got {type(obj_names).__name__}, expected a mapping "
                           "{obj_id: name}")
    out = {}
    for oid, v in bop_json.by_id(obj_names, where, "obj_id").items():
        if not isinstance(v, str) or not v.strip():
            raise DatasetError(f"{where}: obj_id {oid}: name {v!r}, expected a non-empty "
                               "string")
        out[oid] = v.strip()
    return out


def load_models_info(models_dir: str, obj_names=None) -> dict[int, ObjectInfo]:
    """Parse ``models_info.json`` (mm) into :class:`ObjectInfo` (metres) per object id.
    ``name``: ``obj_names[obj_id]`` (see :func:`load_obj_names`), else the entry's optional
    ``"name"`` field, else None."""
    path = os.path.join(models_dir, "models_info.json")
    info = _load_json(path, "BOP models_info.json")
    names = load_obj_names(obj_names)
    out = {}
    for oid, v in bop_json.by_id(info, path, "obj_id").items():
        where = f"obj_id {oid}"
        at = f"{path}: {where}: field"
        if not isinstance(v, dict) or "diameter" not in v:
            raise DatasetError(f"{path}: {where}: missing field 'diameter'")
        diam = float(bop_json.numbers(v["diameter"], 1, f"{at} diameter", "1 number (mm)")[0]
                     ) / 1000.0
        if diam <= 0:
            raise DatasetError(f"{path}: {where}: diameter {diam * 1000} mm, expected > 0")
        disc = []
        for j, s in enumerate(v.get("symmetries_discrete", [])):
            M = bop_json.numbers(s, 16, f"{at} symmetries_discrete[{j}]",
                                 "16 numbers (4x4 row-major, mm)").reshape(4, 4).copy()
            M[:3, :3] = check_rotation(M[:3, :3], f"{path}: {where} symmetries_discrete[{j}]")
            M[:3, 3] /= 1000.0
            disc.append(M)
        cont = []
        for j, s in enumerate(v.get("symmetries_continuous", [])):
            if not isinstance(s, dict) or "axis" not in s or "offset" not in s:
                raise DatasetError(f"{path}: {where}: symmetries_continuous[{j}] needs "
                                   "fields 'axis' and 'offset'")
            axis = bop_json.numbers(s["axis"], 3, f"{at} symmetries_continuous[{j}].axis",
                                    "3 numbers")
            off = bop_json.numbers(s["offset"], 3, f"{at} symmetries_continuous[{j}].offset",
                                   "3 numbers (mm)")
            if np.linalg.norm(axis) < 1e-12:
                raise DatasetError(f"{path}: {where}: symmetries_continuous[{j}].axis is zero")
            cont.append({"axis": axis.tolist(), "offset": (off / 1000.0).tolist()})
        name = names.get(oid)
        if name is None and isinstance(v.get("name"), str) and v["name"].strip():
            name = v["name"].strip()
        out[oid] = ObjectInfo(obj_id=oid, diameter=diam, symmetries_discrete=tuple(disc),
                              symmetries_continuous=tuple(cont),
                              mesh_path=os.path.join(models_dir, f"obj_{oid:06d}.ply"),
                              mesh_scale=0.001, name=name)
    unknown = sorted(set(names) - set(out))
    if unknown:
        raise DatasetError(f"obj_names: obj_ids {unknown} are not in {path} (it lists "
                           f"{sorted(out)})")
    return out


def camera_matrix(cam, path: str, where: str) -> np.ndarray:
    """float64 ``[3, 3]`` K of one ``scene_camera`` entry (``cam_K`` or a pinhole BOP24
    ``cam_model``): :func:`singref6d_jax.data.bop_json.camera_matrix`, its errors naming
    ``path`` and ``where``."""
    return bop_json.camera_matrix(cam, f"{path}: {where}")


def _index_images(d: str, prefer: str | None) -> dict[int, str]:
    """``{im_id: path}`` of the images named ``{im_id}.{ext}`` in ``d``; where one id has
    several extensions, ``prefer`` wins, then the order of ``_IMG_EXT``."""
    rank = {e: i + 1 for i, e in enumerate(_IMG_EXT)}
    if prefer is not None:
        rank[prefer] = 0
    best: dict[int, tuple] = {}
    for fn in os.listdir(d):
        stem, ext = os.path.splitext(fn)
        ext = ext.lower()
        if ext in rank and stem.isdigit():
            key = (rank[ext], fn)
            if int(stem) not in best or key < best[int(stem)][0]:
                best[int(stem)] = (key, os.path.join(d, fn))
    return {k: v[1] for k, v in best.items()}


class BOPDataset:
    """Index of one split of a BOP dataset.

    Args:
      root: dataset directory (holding ``models/`` and ``{split}/``).
      split: split directory name (``"test"``, ``"test_primesense"``, ``"train_pbr"``, ...).
      models_dir: directory with ``models_info.json`` and the PLYs, relative to ``root``
        (``"models"``; BOP's subsampled ``"models_eval"`` for MSSD/MSPD points).
      scene_ids: restrict to these scenes (default: every numeric directory).
      require_masks: require ``mask_visib`` files for every instance (if False, missing
        ones are counted in ``counts["instances_without_mask"]``).
      sensor: per-sensor layout (BOP24): read ``scene_camera_{sensor}.json``, ``rgb_{sensor}/``
        ... (see the module docstring). None: the classic layout.
      dataset_name: the BOP dataset name (default: ``root``'s folder name).
      obj_names: ``{obj_id: name}`` or a JSON file of one (see :func:`load_models_info`).
    Attributes:
      records: list of :class:`FrameRecord` (sorted by scene, image); ``extras`` has
        ``modality`` (``"rgb"`` or ``"gray"``).
      objects: ``{obj_id: ObjectInfo}`` (metres).
      dataset_name, split (folder), split_name, split_type, sensor: identity
        (``split_name``/``split_type`` from :func:`split_folder_parts`).
      counts: frames, instances, scenes, images without annotations, ...
    """

    name = "bop"

    def __init__(self, root: str, split: str = "test", *, models_dir: str = "models",
                 scene_ids: Sequence[int] | None = None, require_masks: bool = True,
                 sensor: str | None = None, dataset_name: str | None = None,
                 obj_names=None):
        self.root = os.fspath(root)
        require_file(self.root, "BOP dataset root")
        if sensor is not None and (not isinstance(sensor, str) or not sensor
                                   or os.sep in sensor):
            raise ValueError(f"sensor: got {sensor!r}, expected a sensor name such as "
                             "'photoneo' (the suffix of scene_camera_{sensor}.json)")
        self.sensor = sensor
        self.split = split
        self.split_name, self.split_type = split_folder_parts(split)
        self.dataset_name = (os.path.basename(os.path.normpath(os.path.abspath(self.root)))
                             if dataset_name is None else str(dataset_name))
        self._exts = DATASET_EXTENSIONS.get(self.dataset_name, {})
        self.split_dir = os.path.join(self.root, split)
        require_file(self.split_dir, f"BOP split {split!r}")
        self.objects = load_models_info(os.path.join(self.root, models_dir), obj_names)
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
    def _scene_paths(self, sdir: str, sid: int) -> dict:
        """Files and folders of one scene in the classic or the per-sensor layout."""
        if self.sensor is None:
            p_cam = os.path.join(sdir, "scene_camera.json")
            if not os.path.exists(p_cam):
                sensors = sorted(fn[len("scene_camera_"):-len(".json")]
                                 for fn in os.listdir(sdir)
                                 if fn.startswith("scene_camera_") and fn.endswith(".json"))
                if sensors:
                    raise MissingFileError(
                        f"{p_cam}: missing; the scene has per-sensor camera files (BOP24 "
                        f"layout: scene_camera_{{sensor}}.json for sensors {sensors}); pass "
                        f"sensor= one of {sensors}")
            img_dirs = [os.path.join(sdir, "rgb"), os.path.join(sdir, "gray")]
            suffix, depth, masks = "", "depth", "mask_visib"
        else:
            s = self.sensor
            img_dirs = [os.path.join(sdir, d) for d in (f"rgb_{s}", f"gray_{s}", s)]
            suffix, depth, masks = f"_{s}", f"depth_{s}", f"mask_visib_{s}"
        img_dir = next((d for d in img_dirs if os.path.isdir(d)), None)
        if img_dir is None:
            raise MissingFileError(f"scene {sid} image directory: missing; looked for "
                                   + ", ".join(img_dirs))
        base = os.path.basename(img_dir)
        modality = "gray" if base.startswith("gray") else "rgb"
        return {"cam": os.path.join(sdir, f"scene_camera{suffix}.json"),
                "gt": os.path.join(sdir, f"scene_gt{suffix}.json"),
                "info": os.path.join(sdir, f"scene_gt_info{suffix}.json"),
                "img": img_dir, "modality": modality,
                "depth": os.path.join(sdir, depth), "mask": os.path.join(sdir, masks)}

    def _index_scene(self, sid: int, require_masks: bool) -> None:
        sdir = os.path.join(self.split_dir, f"{sid:06d}")
        paths = self._scene_paths(sdir, sid)
        p_cam, p_gt, p_info = paths["cam"], paths["gt"], paths["info"]
        cams = _load_json(p_cam, f"scene {sid} camera file")
        gts = _load_json(p_gt, f"scene {sid} ground-truth file")
        infos = _load_json(p_info, "") if os.path.exists(p_info) else None
        if infos is None:
            self.counts["scenes_without_gt_info"] += 1
        cams = bop_json.by_id(cams, p_cam, "im_id")
        gts = bop_json.by_id(gts, p_gt, "im_id")
        if infos is not None:
            infos = bop_json.by_id(infos, p_info, "im_id")
        rgb_dir, modality = paths["img"], paths["modality"]
        depth_dir = require_file(paths["depth"], f"scene {sid} depth directory")
        rgb_files = _index_images(rgb_dir, self._exts.get(modality))
        depth_files = _index_images(depth_dir, self._exts.get("depth"))
        self.counts["images_without_annotations"] += len(set(rgb_files) - set(gts))
        for im in sorted(gts):
            where = f"im_id {im}"
            if im not in cams:
                raise DatasetError(f"{p_cam}: {where}: missing (listed in {p_gt})")
            K, dscale = bop_json.scene_camera_entry(cams[im], f"{p_cam}: {where}",
                                                    require_depth_scale=True)
            if im not in rgb_files:
                raise MissingFileError(f"{rgb_dir}: missing image {im:06d} (any of "
                                       f"{', '.join(_IMG_EXT)}) for {where} listed in {p_gt}")
            if im not in depth_files:
                raise MissingFileError(f"{depth_dir}: missing depth image {im:06d} (any of "
                                       f"{', '.join(_IMG_EXT)}) for {where} in {p_gt}")
            dpath = depth_files[im]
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
                oid, R, t_mm = bop_json.scene_gt_entry(a, f"{p_gt}: {gw}")
                if oid not in self.objects:
                    raise DatasetError(f"{p_gt}: {gw}: unknown obj_id {oid} (models_info.json "
                                       f"lists {sorted(self.objects)})")
                R = check_rotation(R, f"{p_gt}: {gw} cam_R_m2c")
                t = t_mm / 1000.0
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = R, t
                vf, ex = None, {}
                if info is not None:
                    e = info[g]
                    if not isinstance(e, dict) or "visib_fract" not in e:
                        raise DatasetError(f"{p_info}: {gw}: missing field 'visib_fract'")
                    vf = float(bop_json.numbers(e["visib_fract"], 1,
                                                f"{p_info}: {gw}: field visib_fract",
                                                "1 number")[0])
                    if "bbox_visib" in e:
                        ex["bbox_visib"] = bop_json.numbers(
                            e["bbox_visib"], 4, f"{p_info}: {gw}: field bbox_visib",
                            "4 numbers (x, y, w, h)").astype(int).tolist()
                mpath = os.path.join(paths["mask"], f"{im:06d}_{g:06d}.png")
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
                instances=tuple(insts), extras={"modality": modality}))
        self.counts["frames"] = len(self.records)

    # ------------------------------------------------------------------ loading
    def load_depth(self, record: FrameRecord) -> np.ndarray:
        """float32 ``[H, W]`` depth in metres (0 = invalid). The raw image (16-bit PNG/TIFF,
        or a float TIFF) times ``depth_scale``; non-finite or negative raw values are
        invalid (0)."""
        raw = read_depth_raw(record.depth_path)
        if raw.ndim != 2:
            raise DatasetError(f"{record.depth_path}: depth image has shape {raw.shape}, "
                               "expected a single-channel [H, W] image")
        d = raw.astype(np.float64) * record.depth_scale_m
        d[~np.isfinite(d) | (d < 0)] = 0.0
        return d.astype(np.float32)

    def load(self, record: FrameRecord) -> Frame:
        """Pixels of ``record`` (gray images as 3-channel RGB). An instance whose mask file
        is missing (possible only with ``require_masks=False``) gets an all-False mask and
        its ``gt_id`` is listed in ``frame.extras["missing_masks"]``."""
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
