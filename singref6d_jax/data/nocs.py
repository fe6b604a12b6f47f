"""NOCS REAL275 (``real_test`` / ``real_train``), converted to metres.

Layout::

    ROOT/{split}/scene_N/XXXX_color.png     RGB (stored BGR by OpenCV)
    ROOT/{split}/scene_N/XXXX_depth.png     uint16 millimetres (a 3-channel legacy
                                            encoding, depth = ch1 * 256 + ch2, is accepted)
    ROOT/{split}/scene_N/XXXX_mask.png      instance ids, 255 = background
    ROOT/{split}/scene_N/XXXX_coord.png     NOCS map (optional, path kept in extras)
    ROOT/{split}/scene_N/XXXX_meta.txt      one line per instance: "inst_id class_id
                                            model_name" (a 4-column "inst_id class_id
                                            synset model_id" form is accepted too)
    GT_DIR/results_{split}_scene_N_XXXX.pkl NOCS ground truth: gt_class_ids [n],
                                            gt_RTs [n, 4, 4] with the scale folded in
    ROOT/obj_models/{split}/{model_name}.obj  models in metres

Ground truth: ``gt_RTs[i] = [[s R, t], [0, 1]]`` with ``t`` in metres; we recover
``s = det(sR)^(1/3)`` and ``R = sR / s`` (checked to be a rotation) and keep ``s`` as
``InstanceRecord.extras["nocs_scale"]`` (the factor from NOCS-normalised coordinates to
metres). The pose returned maps the **metric** model (the ``.obj``, assumed centred and in
the NOCS canonical orientation) to the camera. The entries of ``gt_RTs`` follow the sorted
instance ids of ``_meta.txt``; when the pickle has fewer entries, the ids present in the
mask are used (as the NOCS code does) and their class ids must match ``gt_class_ids``.
A per-frame ``XXXX_label.pkl`` (``instance_ids``, ``class_ids``, ``rotations``,
``translations``, ``scales``) next to the images is used when no NOCS pickle directory
exists.

Object ids are the model names (strings). Categories bottle, bowl and can are given a
continuous symmetry about the model ``y`` axis (NOCS convention); mugs are treated as
asymmetric.
"""

from __future__ import annotations

import os
import pickle
import re
from typing import Sequence

import numpy as np

from singref6d_jax.data.base import (DatasetError, Frame, FrameRecord, InstanceRecord,
                                     MissingFileError, ObjectInfo, build_frame,
                                     check_rotation, natural_key, read_depth_raw, read_mask,
                                     read_rgb, require_file, select_scenes)

__all__ = ["NOCSDataset", "REAL275_K", "NOCS_CLASSES", "NOCS_SYMMETRIC_CLASSES",
           "parse_meta", "read_nocs_depth"]

REAL275_K = np.array([[591.0125, 0.0, 322.525], [0.0, 590.16775, 244.11084],
                      [0.0, 0.0, 1.0]], np.float32)
NOCS_CLASSES = {1: "bottle", 2: "bowl", 3: "camera", 4: "can", 5: "laptop", 6: "mug"}
NOCS_SYMMETRIC_CLASSES = (1, 2, 4)


def parse_meta(path: str) -> list[tuple[int, int, str]]:
    """``[(inst_id, class_id, model_name), ...]`` sorted by ``inst_id``."""
    require_file(path, "NOCS meta file")
    out = []
    with open(path) as f:
        for ln, line in enumerate(f, 1):
            parts = line.split()
            if not parts:
                continue
            if len(parts) not in (3, 4):
                raise DatasetError(f"{path}: line {ln}: got {len(parts)} columns, expected "
                                   "'inst_id class_id model_name'")
            try:
                iid, cid = int(parts[0]), int(parts[1])
            except ValueError:
                raise DatasetError(f"{path}: line {ln}: inst_id/class_id {parts[:2]} are not "
                                   "integers") from None
            out.append((iid, cid, parts[-1]))
    ids = [o[0] for o in out]
    if len(set(ids)) != len(ids):
        raise DatasetError(f"{path}: duplicate inst_id in {ids}")
    return sorted(out)


def read_nocs_depth(path: str) -> np.ndarray:
    """float32 ``[H, W]`` metres from a NOCS depth PNG (mm)."""
    d = read_depth_raw(path)
    if d.ndim == 3:
        d = d[:, :, 1].astype(np.uint32) * 256 + d[:, :, 2]
    return (d.astype(np.float64) / 1000.0).astype(np.float32)


def _read_label_image(path: str) -> np.ndarray:
    m = read_mask(path)
    return m[:, :, 2] if m.ndim == 3 else m


class NOCSDataset:
    """Index of NOCS REAL275 frames.

    Args:
      root: dataset directory holding ``{split}/`` (and by default ``gts/{split}`` and
        ``obj_models/{split}``).
      split: ``"real_test"`` or ``"real_train"``.
      gt_dir: directory of NOCS GT pickles (default ``ROOT/gts/{split}``).
      models_dir: directory of ``{model_name}.obj`` (default ``ROOT/obj_models/{split}``).
      scenes: restrict to these scene names (``"scene_1"``, ...).
    Attributes:
      records, objects (``{model_name: ObjectInfo}``), obj_classes (``{model_name:
      class_id}``), counts.
    """

    name = "real275"

    def __init__(self, root: str, split: str = "real_test", *, gt_dir: str | None = None,
                 models_dir: str | None = None, scenes: Sequence[str] | None = None):
        self.root = os.fspath(root)
        require_file(self.root, "NOCS dataset root")
        self.split = split
        sdir = require_file(os.path.join(self.root, split), f"NOCS split {split!r}")
        self.gt_dir = gt_dir if gt_dir is not None else os.path.join(self.root, "gts", split)
        if gt_dir is not None:
            require_file(gt_dir, "NOCS ground-truth directory")
        self.models_dir = (models_dir if models_dir is not None
                           else os.path.join(self.root, "obj_models", split))
        found = sorted((d for d in os.listdir(sdir) if os.path.isdir(os.path.join(sdir, d))),
                       key=natural_key)
        use = select_scenes(found, scenes, sdir)
        self.obj_classes: dict[str, int] = {}
        self.counts = {"scenes": len(use), "frames": 0, "instances": 0,
                       "instances_without_gt": 0, "frames_without_instances": 0}
        self.records: list[FrameRecord] = []
        for sc in use:
            self._index_scene(os.path.join(sdir, sc), sc)
        self.counts["frames"] = len(self.records)
        self.objects = {}
        for name, cid in sorted(self.obj_classes.items()):
            sym = ({"axis": [0.0, 1.0, 0.0], "offset": [0.0, 0.0, 0.0]},) \
                if cid in NOCS_SYMMETRIC_CLASSES else ()
            self.objects[name] = ObjectInfo(obj_id=name, diameter=None,
                                            symmetries_continuous=sym,
                                            mesh_path=os.path.join(self.models_dir,
                                                                   f"{name}.obj"))

    def _gt_path(self, scene: str, im: int) -> str:
        return os.path.join(self.gt_dir, f"results_{self.split}_{scene}_{im:04d}.pkl")

    def _index_scene(self, path: str, scene: str) -> None:
        ims = sorted(int(m.group(1)) for fn in os.listdir(path)
                     if (m := re.fullmatch(r"(\d+)_color\.png", fn)))
        use_nocs_gt = os.path.isdir(self.gt_dir)
        for im in ims:
            stem = os.path.join(path, f"{im:04d}")
            rgb, dpt = stem + "_color.png", stem + "_depth.png"
            msk, meta_p = stem + "_mask.png", stem + "_meta.txt"
            for p, what in ((dpt, "depth image"), (msk, "mask image"), (meta_p, "meta file")):
                if not os.path.exists(p):
                    raise MissingFileError(f"{p}: missing {what} for {rgb}")
            meta = parse_meta(meta_p)
            for iid, cid, name in meta:
                prev = self.obj_classes.setdefault(name, cid)
                if prev != cid:
                    raise DatasetError(f"{meta_p}: model {name!r} has class_id {cid}, but "
                                       f"class_id {prev} elsewhere")
            if use_nocs_gt:
                insts = self._instances_nocs(self._gt_path(scene, im), meta, msk)
            else:
                lab = stem + "_label.pkl"
                if not os.path.exists(lab):
                    raise MissingFileError(
                        f"{self._gt_path(scene, im)}: missing ground truth for {rgb} "
                        f"(no NOCS GT directory {self.gt_dir} and no {lab})")
                insts = self._instances_label(lab, meta)
            self.counts["instances"] += len(insts)
            self.counts["instances_without_gt"] += len(meta) - len(insts)
            if not insts:
                self.counts["frames_without_instances"] += 1
            extras = {"coord_path": stem + "_coord.png"} if os.path.exists(
                stem + "_coord.png") else {}
            self.records.append(FrameRecord(
                dataset=self.name, scene_id=scene, im_id=im, rgb_path=rgb, depth_path=dpt,
                depth_scale_m=0.001, K=REAL275_K.copy(), instances=tuple(insts),
                label_path=msk, extras=extras))

    @staticmethod
    def _load_pickle(path: str) -> dict:
        require_file(path, "NOCS ground-truth pickle")
        try:
            with open(path, "rb") as f:
                d = pickle.load(f)
        except Exception as e:  # noqa: BLE001 - report any unpickling failure
            raise DatasetError(f"{path}: could not be unpickled ({type(e).__name__}: {e})") \
                from None
        if not isinstance(d, dict):
            raise DatasetError(f"{path}: expected a dict, got {type(d).__name__}")
        return d

    def _instances_nocs(self, gt_path, meta, mask_path) -> list[InstanceRecord]:
        d = self._load_pickle(gt_path)
        for fld in ("gt_class_ids", "gt_RTs"):
            if fld not in d:
                raise DatasetError(f"{gt_path}: missing field {fld!r}")
        cls = np.asarray(d["gt_class_ids"]).reshape(-1).astype(np.int64)
        RTs = np.asarray(d["gt_RTs"], np.float64)
        if RTs.ndim != 3 or RTs.shape[1:] != (4, 4) or RTs.shape[0] != cls.size:
            raise DatasetError(f"{gt_path}: field gt_RTs has shape {RTs.shape}, expected "
                               f"[{cls.size}, 4, 4] like gt_class_ids")
        if cls.size == len(meta):
            chosen = meta
        else:  # NOCS drops instances absent from the mask
            present = set(np.unique(_read_label_image(mask_path)).tolist()) - {255}
            chosen = [m for m in meta if m[0] in present]
        if len(chosen) != cls.size or any(c != m[1] for c, m in zip(cls, chosen)):
            raise DatasetError(f"{gt_path}: field gt_class_ids {cls.tolist()} does not match "
                               f"the instances of the meta file {[m[:2] for m in meta]}")
        handle = d.get("gt_handle_visibility")
        out = []
        for g, ((iid, cid, name), RT) in enumerate(zip(chosen, RTs)):
            sR = RT[:3, :3]
            det = np.linalg.det(sR)
            if not np.isfinite(det) or det <= 0:
                raise DatasetError(f"{gt_path}: gt_RTs[{g}] has det {det}, expected s^3 > 0")
            s = det ** (1.0 / 3.0)
            R = check_rotation(sR / s, f"{gt_path}: gt_RTs[{g}] / scale", tol=1e-2)
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, RT[:3, 3]
            ex = {"nocs_scale": float(s), "class_id": cid}
            if handle is not None:
                ex["handle_visible"] = bool(np.asarray(handle).reshape(-1)[g])
            out.append(InstanceRecord(obj_id=name, gt_id=g, T_m2c=T.astype(np.float32),
                                      mask_value=iid, extras=ex))
        return out

    def _instances_label(self, path, meta) -> list[InstanceRecord]:
        d = self._load_pickle(path)
        for fld in ("instance_ids", "rotations", "translations"):
            if fld not in d:
                raise DatasetError(f"{path}: missing field {fld!r}")
        ids = np.asarray(d["instance_ids"]).reshape(-1).astype(np.int64)
        Rs = np.asarray(d["rotations"], np.float64)
        ts = np.asarray(d["translations"], np.float64)
        if Rs.shape != (ids.size, 3, 3) or ts.shape != (ids.size, 3):
            raise DatasetError(f"{path}: rotations {Rs.shape} / translations {ts.shape}, "
                               f"expected [{ids.size}, 3, 3] / [{ids.size}, 3]")
        scales = np.asarray(d.get("scales", np.ones(ids.size)), np.float64).reshape(-1)
        by_id = {m[0]: m for m in meta}
        out = []
        for g, iid in enumerate(ids.tolist()):
            if iid not in by_id:
                raise DatasetError(f"{path}: instance_ids[{g}] = {iid} is not in the meta file")
            _, cid, name = by_id[iid]
            T = np.eye(4)
            T[:3, :3] = check_rotation(Rs[g], f"{path}: rotations[{g}]", tol=1e-2)
            T[:3, 3] = ts[g]
            out.append(InstanceRecord(obj_id=name, gt_id=g, T_m2c=T.astype(np.float32),
                                      mask_value=iid, extras={"nocs_scale": float(scales[g]),
                                                              "class_id": cid}))
        return out

    # ------------------------------------------------------------------ loading
    def load_depth(self, record: FrameRecord) -> np.ndarray:
        return read_nocs_depth(record.depth_path)

    def load(self, record: FrameRecord) -> Frame:
        rgb = read_rgb(record.rgb_path)
        depth = self.load_depth(record)
        lab = _read_label_image(record.label_path)
        masks = [lab == inst.mask_value for inst in record.instances]
        return build_frame(record, rgb, depth, masks)

    def __len__(self) -> int:
        return len(self.records)

