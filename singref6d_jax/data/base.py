"""Common records, frames and the depth-training dataset interface for every loader.

Loaders (:mod:`.bop`, :mod:`.nocs`, :mod:`.clearpose`) index a dataset into light
:class:`FrameRecord` objects (paths, intrinsics and ground-truth poses, no pixels) and
load a record into a :class:`Frame` (pixels) on demand. Units are converted at the loader
boundary: metres, float32 ``T_m2c`` (object -> camera), RGB uint8.

Bad input raises :class:`DatasetError` (a ``ValueError``) whose message names the file and
the field; a missing file raises :class:`MissingFileError` (also a ``FileNotFoundError``).
Nothing is dropped silently: loaders keep a ``counts`` dict (frames indexed, images without
annotations, ...), and :class:`DepthDataset` reports the frames it skipped.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from typing import Any, Mapping, Protocol, Sequence, Union

import cv2
import numpy as np

from singref6d_jax.metrics.depth import D_MAX, D_MIN  # the paper's depth range (metres)

__all__ = [
    "ObjId", "SceneId", "DatasetError", "MissingFileError", "InstanceRecord", "FrameRecord",
    "Frame", "ObjectInfo", "FrameSource", "InMemorySource", "DepthDataset", "split_scenes",
    "build_frame",
    "read_rgb", "read_depth_raw", "read_mask", "require_file", "read_json_doc", "check_rotation",
    "natural_key",
    "select_scenes",
    "D_MIN", "D_MAX",
]

ObjId = Union[int, str]
SceneId = Union[int, str]


class DatasetError(ValueError):
    """A dataset file is malformed (message names the file and the field)."""


class MissingFileError(DatasetError, FileNotFoundError):
    """A file or directory the layout requires does not exist (message names it)."""


def require_file(path: str, what: str) -> str:
    """Return ``path`` if it exists, else raise :class:`MissingFileError` naming it."""
    if not os.path.exists(path):
        raise MissingFileError(f"{what}: missing file or directory {path}")
    return path


def read_json_doc(path: str, what: str, fmt: str, hint: str = ""):
    """The JSON object in ``path`` whose ``"format"`` field is ``fmt``: a missing file is a
    :class:`MissingFileError` naming ``what``; invalid JSON, a non-object or another format a
    :class:`DatasetError` naming the file (``hint`` says what the format is)."""
    import json

    if not os.path.exists(path):
        raise MissingFileError(f"{what}: missing file {path}")
    try:
        with open(path) as f:
            doc = json.load(f)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: invalid JSON ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != fmt:
        raise DatasetError(f"{path}: field 'format' is not {fmt!r}{hint}")
    return doc


def select_scenes(found: Sequence[str], scenes, where: str) -> list:
    """The scenes to use: all ``found`` ones when ``scenes`` is None, else ``scenes`` (each
    must be among ``found``). Raises :class:`MissingFileError` naming the missing scenes,
    or when there are none."""
    use = list(found) if scenes is None else list(scenes)
    missing = [s for s in use if s not in found]
    if missing:
        raise MissingFileError(f"scenes: {missing} missing under {where} (found {list(found)})")
    if not use:
        raise MissingFileError(f"{where}: no scene directories")
    return use


def check_rotation(R: np.ndarray, where: str, tol: float = 1e-3) -> np.ndarray:
    """Validate a 3x3 rotation (orthonormal, det +1 within ``tol``) and re-orthonormalise
    it (nearest rotation by SVD). Raises :class:`DatasetError` mentioning ``where``."""
    R = np.asarray(R, np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise DatasetError(f"{where}: got a rotation of shape {R.shape} (or non-finite), "
                           "expected a finite 3x3 matrix")
    if np.abs(R @ R.T - np.eye(3)).max() > tol or abs(np.linalg.det(R) - 1) > tol:
        raise DatasetError(f"{where}: got a matrix that is not a rotation "
                           f"(|R R^T - I|max = {np.abs(R @ R.T - np.eye(3)).max():.3g}, "
                           f"det = {np.linalg.det(R):.4f}), expected orthonormal with det +1")
    U, _, Vt = np.linalg.svd(R)
    Rn = U @ Vt
    if np.linalg.det(Rn) < 0:
        U[:, -1] *= -1
        Rn = U @ Vt
    return Rn


# ------------------------------------------------------------------------- records
@dataclass(frozen=True, eq=False)
class InstanceRecord:
    """One annotated object instance in a frame.

    Attributes:
      obj_id: object identity (BOP/ClearPose int id, NOCS model name).
      gt_id: index of the instance in the frame's annotation list.
      T_m2c: float32 ``[4, 4]`` object -> camera pose, metres.
      mask_path: per-instance mask image (BOP ``mask_visib``), or None.
      mask_value: the label value of the instance in the frame's label image (NOCS
        instance id, ClearPose class index), or None.
      visib_fract: visible fraction (BOP ``scene_gt_info``), None if unknown.
      extras: loader-specific values (e.g. NOCS ``nocs_scale``).
    """
    obj_id: ObjId
    gt_id: int
    T_m2c: np.ndarray
    mask_path: str | None = None
    mask_value: int | None = None
    visib_fract: float | None = None
    extras: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class FrameRecord:
    """One frame, indexed but not loaded.

    Attributes:
      dataset: loader name (``"bop"``, ``"real275"``, ``"clearpose"``, ...).
      scene_id: scene identity (the unit of the train/test split and of "different
        scene" pairs). im_id: image id within the scene.
      rgb_path, depth_path: image files (depth: raw integer image).
      depth_scale_m: metres per raw depth unit.
      K: float32 ``[3, 3]``.
      instances: annotated objects.
      label_path: label image with one value per instance (NOCS mask, ClearPose label).
      extras: loader-specific paths/values.
    """
    dataset: str
    scene_id: SceneId
    im_id: int
    rgb_path: str
    depth_path: str | None
    depth_scale_m: float
    K: np.ndarray
    instances: tuple[InstanceRecord, ...]
    label_path: str | None = None
    extras: Mapping[str, Any] = field(default_factory=dict)

    @property
    def key(self) -> tuple:
        return (self.scene_id, self.im_id)


@dataclass(eq=False)
class Frame:
    """A loaded frame.

    Attributes:
      rgb: uint8 ``[H, W, 3]`` (RGB order).
      depth: float32 ``[H, W]`` metres, ``0`` = invalid (not clamped; see DepthDataset).
      valid: bool ``[H, W]`` = ``depth > 0``.
      masks: ``{obj_id: bool [H, W]}`` visible mask (union over instances of that object).
      poses: ``{obj_id: float32 [4, 4]}`` object -> camera (first instance of each object;
        ``duplicate_obj_ids`` lists objects present more than once, whose poses are in
        ``instances`` / ``instance_masks``).
      K: float32 ``[3, 3]``. scene_id, im_id: identity.
      instances: the record's :class:`InstanceRecord` tuple; instance_masks aligned with it.
    """
    rgb: np.ndarray
    depth: np.ndarray
    valid: np.ndarray
    masks: dict
    poses: dict
    K: np.ndarray
    scene_id: SceneId
    im_id: int
    instances: tuple = ()
    instance_masks: tuple = ()
    duplicate_obj_ids: tuple = ()
    extras: dict = field(default_factory=dict)


def build_frame(record: FrameRecord, rgb: np.ndarray, depth: np.ndarray,
                instance_masks: Sequence[np.ndarray], extras: dict | None = None) -> Frame:
    """Assemble a :class:`Frame` (shared by the loaders); checks image sizes agree."""
    H, W = rgb.shape[:2]
    if depth.shape != (H, W):
        raise DatasetError(f"{record.depth_path}: depth has shape {depth.shape}, expected "
                           f"{(H, W)} like {record.rgb_path}")
    masks, poses, dup = {}, {}, []
    for inst, m in zip(record.instances, instance_masks):
        if m.shape != (H, W):
            raise DatasetError(f"{inst.mask_path or record.label_path}: mask has shape "
                               f"{m.shape}, expected {(H, W)}")
        if inst.obj_id in poses:
            dup.append(inst.obj_id)
            masks[inst.obj_id] = masks[inst.obj_id] | m
        else:
            poses[inst.obj_id] = np.asarray(inst.T_m2c, np.float32)
            masks[inst.obj_id] = m
    depth = depth.astype(np.float32)
    return Frame(rgb=rgb, depth=depth, valid=depth > 0, masks=masks, poses=poses,
                 K=np.asarray(record.K, np.float32), scene_id=record.scene_id,
                 im_id=record.im_id, instances=record.instances,
                 instance_masks=tuple(instance_masks), duplicate_obj_ids=tuple(sorted(
                     set(dup), key=str)), extras=dict(extras or {}))


@dataclass(frozen=True, eq=False)
class ObjectInfo:
    """Model metadata for evaluation (metres).

    Attributes:
      obj_id: identity. diameter: metres (None = compute from the mesh).
      symmetries_discrete: tuple of float64 ``[4, 4]`` (translation in metres).
      symmetries_continuous: tuple of ``{"axis": [3], "offset": [3] metres}``.
      mesh_path: model file. mesh_scale: factor from file units to metres.
      name: human-readable object name where the dataset provides one (None otherwise).
    """
    obj_id: ObjId
    diameter: float | None
    symmetries_discrete: tuple = ()
    symmetries_continuous: tuple = ()
    mesh_path: str | None = None
    mesh_scale: float = 1.0
    name: str | None = None

    @property
    def symmetric(self) -> bool:
        return bool(self.symmetries_discrete or self.symmetries_continuous)

    def load_mesh(self):
        """The model as a ``trimesh.Trimesh`` in metres (object frame)."""
        import trimesh

        if self.mesh_path is None:
            raise DatasetError(f"object {self.obj_id!r}: no model file known (mesh_path None)")
        require_file(self.mesh_path, f"model of object {self.obj_id!r}")
        mesh = trimesh.load(self.mesh_path, force="mesh", process=False)
        if not hasattr(mesh, "vertices") or len(mesh.vertices) == 0:
            raise DatasetError(f"{self.mesh_path}: no triangle mesh could be read")
        mesh = mesh.copy()
        mesh.vertices = np.asarray(mesh.vertices, np.float64) * self.mesh_scale
        return mesh


# ------------------------------------------------------------------------ image io
def read_rgb(path: str) -> np.ndarray:
    """uint8 ``[H, W, 3]`` RGB from a PNG/JPG/TIFF: 8-bit as stored, 16-bit scaled by
    1/257; grey (single-channel) images are repeated to 3 channels."""
    require_file(path, "rgb image")
    im = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if im is None:
        raise DatasetError(f"{path}: could not be decoded as an image")
    if im.dtype not in (np.uint8, np.uint16):
        raise DatasetError(f"{path}: image of dtype {im.dtype}, expected 8- or 16-bit "
                           "unsigned integers")
    if im.ndim == 3 and im.shape[2] == 1:
        im = im[..., 0]
    if im.ndim not in (2, 3) or (im.ndim == 3 and im.shape[2] not in (3, 4)):
        raise DatasetError(f"{path}: image of shape {im.shape}, expected [H, W] grey, "
                           "[H, W, 3] or [H, W, 4]")
    if im.dtype == np.uint16:
        im = (im / 257.0).round().astype(np.uint8)
    if im.ndim == 2:
        im = np.repeat(im[..., None], 3, axis=-1)
    elif im.shape[2] == 4:
        im = cv2.cvtColor(im, cv2.COLOR_BGRA2RGB)
    else:
        im = cv2.cvtColor(im[..., :3], cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(im)


def read_depth_raw(path: str) -> np.ndarray:
    """The raw depth image (integer ``[H, W]`` or ``[H, W, C]``) as stored."""
    require_file(path, "depth image")
    d = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if d is None:
        raise DatasetError(f"{path}: could not be decoded as a depth image")
    return d


def read_mask(path: str) -> np.ndarray:
    """Label/mask image as stored (``[H, W]``; multi-channel images keep all channels)."""
    require_file(path, "mask image")
    m = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if m is None:
        raise DatasetError(f"{path}: could not be decoded as a mask image")
    return m


# --------------------------------------------------------------------- sources
class FrameSource(Protocol):
    """What :class:`DepthDataset` and the pair builder need from a loader (a source may
    also offer ``load_depth(record) -> float32 [H, W] metres`` to skip the RGB/masks)."""

    name: str
    records: Sequence[FrameRecord]

    def load(self, record: FrameRecord) -> Frame: ...


class InMemorySource:
    """A :class:`FrameSource` over frames already in memory (e.g. synthetic renders)."""

    def __init__(self, frames: Sequence[Frame], name: str = "memory"):
        self.name = name
        self._frames = list(frames)
        recs = []
        for i, f in enumerate(self._frames):
            if not isinstance(f, Frame):
                raise ValueError(f"frames[{i}]: got {type(f).__name__}, expected a Frame")
            insts = tuple(InstanceRecord(obj_id=o, gt_id=j, T_m2c=np.asarray(T, np.float32))
                          for j, (o, T) in enumerate(f.poses.items()))
            recs.append(FrameRecord(dataset=name, scene_id=f.scene_id, im_id=f.im_id,
                                    rgb_path="", depth_path=None, depth_scale_m=1.0,
                                    K=np.asarray(f.K, np.float32), instances=insts,
                                    extras={"index": i}))
        self.records = recs
        self.counts = {"frames": len(recs)}

    def load(self, record: FrameRecord) -> Frame:
        return self._frames[record.extras["index"]]


def _scene_key(s):
    return (isinstance(s, str), s)


def split_scenes(scene_ids: Sequence[SceneId], train_fraction: float = 0.8,
                 seed: int = 0) -> tuple[list, list]:
    """Scene-level split: shuffle the sorted unique scene ids with ``seed`` and put
    ``round(train_fraction * n)`` of them (at least 1, and at most ``n - 1`` when
    ``n > 1`` so the test split is never empty) in the training split.
    Returns ``(train_scene_ids, test_scene_ids)``, each sorted."""
    if not (0.0 < train_fraction <= 1.0):
        raise ValueError(f"train_fraction: got {train_fraction!r}, expected in (0, 1]")
    uniq = sorted(set(scene_ids), key=_scene_key)
    n = len(uniq)
    if n == 0:
        return [], []
    order = np.random.default_rng(seed).permutation(n)
    n_train = int(round(train_fraction * n))
    n_train = max(1, min(n_train, n - 1 if n > 1 and train_fraction < 1.0 else n))
    train = sorted((uniq[i] for i in order[:n_train]), key=_scene_key)
    test = sorted((uniq[i] for i in order[n_train:]), key=_scene_key)
    return train, test


class DepthDataset:
    """Frames for depth fine-tuning/evaluation: the interface the training loop uses.

    ``ds[i]`` is a dict of NumPy arrays:

    * ``rgb``: uint8 ``[H, W, 3]``;
    * ``depth``: float32 ``[H, W]`` metres, clamped to ``[d_min, d_max]`` where valid and
      ``0`` where invalid;
    * ``valid``: bool ``[H, W]`` (raw ground-truth depth ``> 0`` and finite);
    * ``obj_mask``: bool ``[H, W]``, union of the annotated object masks;
    * ``K``: float32 ``[3, 3]``.

    Split: ``"train"`` / ``"test"`` use :func:`split_scenes` (80 % of the scenes for
    training by default, fixed ``seed``) unless ``test_scenes`` lists the test scenes
    explicitly; ``"all"`` keeps every frame.

    Frames with fewer than ``min_valid_pixels`` valid depth pixels are skipped at
    construction (the depth of every frame of the split is read once) and reported in
    ``skipped`` (list of ``(scene_id, im_id)``) and ``stats``.
    """

    def __init__(self, source: FrameSource, split: str = "train", *,
                 train_fraction: float = 0.8, seed: int = 0,
                 test_scenes: Sequence[SceneId] | None = None, d_min: float = D_MIN,
                 d_max: float = D_MAX, min_valid_pixels: int = 1):
        if split not in ("train", "test", "all"):
            raise ValueError(f"split: got {split!r}, expected 'train', 'test' or 'all'")
        if not (np.isfinite(d_min) and np.isfinite(d_max) and 0 < d_min < d_max):
            raise ValueError(f"d_min/d_max: got {d_min!r}, {d_max!r}, expected 0 < d_min < "
                             "d_max (metres)")
        if min_valid_pixels < 1:
            raise ValueError(f"min_valid_pixels: got {min_valid_pixels}, expected >= 1")
        self.source = source
        self.split = split
        self.d_min, self.d_max = float(d_min), float(d_max)
        recs = list(source.records)
        scenes = [r.scene_id for r in recs]
        if test_scenes is not None:
            known = set(scenes)
            unknown = [s for s in test_scenes if s not in known]
            if unknown:
                raise ValueError(f"test_scenes: got unknown scene ids {unknown}, expected "
                                 f"some of {sorted(known, key=_scene_key)}")
            test = sorted(set(test_scenes), key=_scene_key)
            train = sorted(known - set(test), key=_scene_key)
        else:
            train, test = split_scenes(scenes, train_fraction, seed)
        self.train_scenes, self.test_scenes = train, test
        keep = {"train": set(train), "test": set(test), "all": set(scenes)}[split]
        cand = [r for r in recs if r.scene_id in keep]
        self.records: list[FrameRecord] = []
        self.skipped: list[tuple] = []
        for r in cand:
            d = self._depth(r)
            if int((d > 0).sum()) >= min_valid_pixels:
                self.records.append(r)
            else:
                self.skipped.append(r.key)
        self.stats = {"frames_in_source": len(recs), "frames_in_split": len(cand),
                      "frames": len(self.records), "skipped_no_valid_depth":
                      len(self.skipped), "scenes_train": len(train), "scenes_test": len(test)}

    def _depth(self, record: FrameRecord) -> np.ndarray:
        fast = getattr(self.source, "load_depth", None)   # depth only, if the source can
        return fast(record) if fast is not None else self.source.load(record).depth

    def __len__(self) -> int:
        return len(self.records)

    def record(self, i: int) -> FrameRecord:
        return self.records[i]

    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} frames")
        f = self.source.load(self.records[i])
        raw = np.asarray(f.depth, np.float32)
        valid = np.isfinite(raw) & (raw > 0)
        depth = np.where(valid, np.clip(raw, self.d_min, self.d_max), 0.0).astype(np.float32)
        H, W = depth.shape
        obj = np.zeros((H, W), bool)
        for m in f.masks.values():
            obj |= m
        return {"rgb": f.rgb, "depth": depth, "valid": valid, "obj_mask": obj,
                "K": np.asarray(f.K, np.float32)}


def natural_key(name: str):
    """Sort key that orders the digit runs of ``name`` by value (``scene_2`` before
    ``scene_10``), for listing dataset folders."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]
