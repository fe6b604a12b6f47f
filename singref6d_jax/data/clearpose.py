"""ClearPose (transparent objects), converted to metres.

Layout::

    ROOT/set{K}/scene{M}/metadata.mat             per-frame MATLAB structs keyed by the
                                                  6-digit frame id: cls_indexes [n],
                                                  poses [3, 4, n] (object -> camera,
                                                  metres), intrinsic_matrix (or
                                                  camera_intrinsics) [3, 3],
                                                  factor_depth (raw units per metre)
    ROOT/set{K}/scene{M}/{frame:06d}-color.png
    ROOT/set{K}/scene{M}/{frame:06d}-depth.png       raw sensor depth (uint16)
    ROOT/set{K}/scene{M}/{frame:06d}-depth_true.png  ground-truth depth (uint16)
    ROOT/set{K}/scene{M}/{frame:06d}-label.png       class index per pixel (0 = none)

``scene_id`` is ``"set{K}/scene{M}"``; object ids are the integer class indices. Frames
listed in ``metadata.mat`` must have their images; colour images without a metadata entry
are counted in ``counts["images_without_metadata"]``. ``depth="true"`` (default) loads
``-depth_true.png`` as ``Frame.depth`` (the raw sensor depth of transparent objects is
largely missing/wrong); ``depth="raw"`` loads ``-depth.png``. The other depth image's path
is kept in ``FrameRecord.extras``. ``step`` subsamples frames (the paper uses every 100th).
"""

from __future__ import annotations

import os
import re
from typing import Mapping, Sequence

import numpy as np

from singref6d_jax.data.base import (DatasetError, Frame, FrameRecord, InstanceRecord,
                                     MissingFileError, ObjectInfo, build_frame,
                                     check_rotation, natural_key, read_depth_raw, read_mask,
                                     read_rgb, require_file, select_scenes)

__all__ = ["ClearPoseDataset", "load_clearpose_metadata"]

_K_FIELDS = ("intrinsic_matrix", "camera_intrinsics")


def _field(entry, name: str, path: str, frame: str):
    """Field ``name`` of a loadmat struct entry (``[1, 1]`` structured array) or dict."""
    try:
        if isinstance(entry, Mapping):
            v = entry[name]
        else:
            if entry.dtype.names is None or name not in entry.dtype.names:
                raise KeyError(name)
            v = entry[name]
            while isinstance(v, np.ndarray) and v.dtype == object and v.size == 1:
                v = v.reshape(-1)[0]
    except (KeyError, ValueError, IndexError):
        raise DatasetError(f"{path}: frame {frame}: missing field {name!r}") from None
    return np.asarray(v)


def load_clearpose_metadata(path: str) -> dict[str, object]:
    """``{frame_id (6-digit str): struct}`` from a scene's ``metadata.mat``."""
    import scipy.io

    require_file(path, "ClearPose metadata.mat")
    try:
        mat = scipy.io.loadmat(path)
    except Exception as e:  # noqa: BLE001 - report any reader failure with the path
        raise DatasetError(f"{path}: could not be read by scipy.io.loadmat "
                           f"({type(e).__name__}: {e})") from None
    return {k: v for k, v in mat.items() if not k.startswith("__")}


class ClearPoseDataset:
    """Index of ClearPose scenes.

    Args:
      root: directory holding ``set*/scene*/``.
      scenes: restrict to these ``"setK/sceneM"`` ids (default: all found).
      depth: ``"true"`` or ``"raw"`` (see module docstring).
      step: keep every ``step``-th frame id (sorted) of each scene.
      model_dir: optional ``ROOT/model`` directory with ``{name}/{name}.obj``;
        obj_names: optional ``{class_index: name}`` so meshes can be found.
    """

    name = "clearpose"

    def __init__(self, root: str, *, scenes: Sequence[str] | None = None, depth: str = "true",
                 step: int = 1, model_dir: str | None = None,
                 obj_names: Mapping[int, str] | None = None):
        if depth not in ("true", "raw"):
            raise ValueError(f"depth: got {depth!r}, expected 'true' or 'raw'")
        if int(step) != step or step < 1:
            raise ValueError(f"step: got {step!r}, expected a positive int")
        self.root = os.fspath(root)
        require_file(self.root, "ClearPose root")
        found = []
        for sd in sorted(os.listdir(self.root), key=natural_key):
            p = os.path.join(self.root, sd)
            if os.path.isdir(p) and re.fullmatch(r"set\d+", sd):
                for sc in sorted(os.listdir(p), key=natural_key):
                    if os.path.isdir(os.path.join(p, sc)) and re.fullmatch(r"scene\d+", sc):
                        found.append(f"{sd}/{sc}")
        use = select_scenes(found, scenes, f"{self.root} (setK/sceneM)")
        self.depth_kind = depth
        self.counts = {"scenes": len(use), "frames": 0, "instances": 0,
                       "images_without_metadata": 0, "frames_skipped_by_step": 0,
                       "frames_without_instances": 0}
        self.records: list[FrameRecord] = []
        obj_ids = set()
        for sc in use:
            self._index_scene(sc, int(step), obj_ids)
        self.counts["frames"] = len(self.records)
        names = dict(obj_names or {})
        self.objects = {o: ObjectInfo(
            obj_id=o, diameter=None,
            mesh_path=(os.path.join(model_dir, names[o], f"{names[o]}.obj")
                       if model_dir is not None and o in names else None))
            for o in sorted(obj_ids)}

    def _index_scene(self, sc: str, step: int, obj_ids: set) -> None:
        sdir = os.path.join(self.root, sc)
        mpath = os.path.join(sdir, "metadata.mat")
        meta = load_clearpose_metadata(mpath)
        colors = {m.group(1) for fn in os.listdir(sdir)
                  if (m := re.fullmatch(r"(\d+)-color\.png", fn))}
        frames = sorted(meta)
        for fr in frames:
            if not fr.isdigit():
                raise DatasetError(f"{mpath}: variable {fr!r} is not a frame id")
        self.counts["images_without_metadata"] += len(colors - set(frames))
        kept = frames[::step]
        self.counts["frames_skipped_by_step"] += len(frames) - len(kept)
        for fr in kept:
            e = meta[fr]
            stem = os.path.join(sdir, fr)
            paths = {k: f"{stem}-{k}.png" for k in ("color", "depth", "depth_true", "label")}
            for k, p in paths.items():
                if not os.path.exists(p):
                    raise MissingFileError(f"{p}: missing {k} image of frame {fr} listed in "
                                           f"{mpath}")
            cls = _field(e, "cls_indexes", mpath, fr).reshape(-1).astype(np.int64)
            poses = _field(e, "poses", mpath, fr).astype(np.float64)
            if poses.ndim == 2:
                poses = poses[:, :, None]
            if poses.shape != (3, 4, cls.size):
                raise DatasetError(f"{mpath}: frame {fr}: field 'poses' has shape "
                                   f"{poses.shape}, expected (3, 4, {cls.size}) for "
                                   f"cls_indexes {cls.tolist()}")
            K = None
            for kf in _K_FIELDS:
                try:
                    K = _field(e, kf, mpath, fr).astype(np.float64)
                    break
                except DatasetError:
                    continue
            if K is None:
                raise DatasetError(f"{mpath}: frame {fr}: missing field 'intrinsic_matrix' "
                                   "(or 'camera_intrinsics')")
            if K.shape != (3, 3) or not np.all(np.isfinite(K)) or abs(K[0, 0] * K[1, 1]) < 1e-12:
                raise DatasetError(f"{mpath}: frame {fr}: intrinsics of shape {K.shape} are "
                                   "not a valid 3x3 matrix")
            fd = _field(e, "factor_depth", mpath, fr).reshape(-1)
            if fd.size != 1 or not np.isfinite(fd[0]) or fd[0] <= 0:
                raise DatasetError(f"{mpath}: frame {fr}: factor_depth {fd.tolist()}, "
                                   "expected one positive number")
            insts = []
            for g, c in enumerate(cls.tolist()):
                T = np.eye(4)
                T[:3, :3] = check_rotation(poses[:, :3, g], f"{mpath}: frame {fr} poses[:, :, {g}]")
                T[:3, 3] = poses[:, 3, g]
                insts.append(InstanceRecord(obj_id=int(c), gt_id=g, T_m2c=T.astype(np.float32),
                                            mask_value=int(c)))
                obj_ids.add(int(c))
            if not insts:
                self.counts["frames_without_instances"] += 1
            self.counts["instances"] += len(insts)
            main, other = ("depth_true", "depth") if self.depth_kind == "true" else \
                ("depth", "depth_true")
            self.records.append(FrameRecord(
                dataset=self.name, scene_id=sc, im_id=int(fr), rgb_path=paths["color"],
                depth_path=paths[main], depth_scale_m=1.0 / float(fd[0]),
                K=K.astype(np.float32), instances=tuple(insts), label_path=paths["label"],
                extras={f"{other}_path": paths[other]}))

    def load_depth(self, record: FrameRecord) -> np.ndarray:
        raw = read_depth_raw(record.depth_path)
        if raw.ndim != 2:
            raise DatasetError(f"{record.depth_path}: depth image has shape {raw.shape}, "
                               "expected [H, W]")
        return (raw.astype(np.float64) * record.depth_scale_m).astype(np.float32)

    def load(self, record: FrameRecord) -> Frame:
        rgb = read_rgb(record.rgb_path)
        depth = self.load_depth(record)
        lab = read_mask(record.label_path)
        if lab.ndim == 3:
            lab = lab[..., 0]
        masks = [lab == inst.mask_value for inst in record.instances]
        return build_frame(record, rgb, depth, masks)

    def __len__(self) -> int:
        return len(self.records)

