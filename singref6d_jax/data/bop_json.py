"""The one parser of BOP's JSON entries: ``scene_camera.json`` (``cam_K`` or a pinhole BOP24
``cam_model``, ``depth_scale``), ``scene_gt.json`` (``obj_id``, ``cam_R_m2c``, ``cam_t_m2c``)
and ``models_info.json`` (the model box ``min_*`` / ``size_*``), with the JSON loading and
the id-keyed top level they share. Used by the dataset loader (:mod:`.bop`) and by the
command line's ``--camera`` / ``--ref-pose`` / ``--models-info`` readers.

Values come back in the files' units (millimetres; converting is the caller's) as float64.
Errors are :class:`~singref6d_jax.data.base.DatasetError` (a ``ValueError``) whose message
starts with ``at``, the caller's name for the place (``"FILE: im_id 3 gt 0"``,
``"--camera FILE (image 3)"``), then names the field and what was expected. Whether a
rotation is accepted is the caller's policy (the loader re-orthonormalises within 1e-3, the
command line requires a rigid pose within 1e-4), so :func:`scene_gt_entry` checks only the
fields and their numbers; intrinsics are checked here
(:func:`singref6d_jax.geometry.check_intrinsics`).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Mapping

import numpy as np

from singref6d_jax.data.base import DatasetError
from singref6d_jax.geometry import check_intrinsics

__all__ = ["load_json", "numbers", "by_id", "camera_matrix", "scene_camera_entry",
           "scene_gt_entry", "model_box", "PINHOLE_CAM_MODELS", "GT_FIELDS"]

# BOP24 cam_model projection types that are a plain pinhole (params fx, fy, cx, cy)
PINHOLE_CAM_MODELS = ("pinhole", "linear", "cameramodeltype.linear")
GT_FIELDS = "cam_R_m2c (9 numbers row-major) and cam_t_m2c (3 numbers, mm)"


def load_json(path, at: str):
    """The JSON value in the file ``path`` (which the caller has checked exists);
    :class:`DatasetError` ``"<at>: invalid JSON (...)"`` or ``"<at>: not a text (JSON)
    file"``."""
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{at}: invalid JSON ({e})") from None
    except UnicodeDecodeError:
        raise DatasetError(f"{at}: not a text (JSON) file") from None


def numbers(v, n: int, where: str, expected: str, *, finite: bool = True) -> np.ndarray:
    """float64 ``[n]`` from a JSON number / (nested) list of ``n`` numbers; ``where`` names the
    field (``"FILE: field cam_K"``), ``expected`` ends the message. ``finite=False`` leaves
    NaN / inf to a later check (one that names the entry, e.g. ``check_rigid_pose``)."""
    try:
        a = np.asarray(v, np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{where}: is not an array of numbers, expected {expected}") from None
    if a.size != n:
        raise DatasetError(f"{where}: has {a.size} numbers, expected {expected}")
    a = a.reshape(-1)
    if finite and not np.all(np.isfinite(a)):
        i = int(np.flatnonzero(~np.isfinite(a))[0])
        raise DatasetError(f"{where}: got {a[i]}, expected a finite number" if n == 1 else
                           f"{where}: got a non-finite entry ({a[i]} at index {i}), expected "
                           "finite numbers")
    return a


def by_id(obj, at: str, what: str) -> dict:
    """``{int id: value}`` of a JSON object keyed by ids (a whole ``scene_camera.json`` /
    ``scene_gt.json`` keyed by ``im_id``, a ``models_info.json`` keyed by ``obj_id``)."""
    if not isinstance(obj, Mapping):
        raise DatasetError(f"{at}: got a JSON {type(obj).__name__}, expected an object "
                           f"keyed by {what}")
    out = {}
    for k, v in obj.items():
        try:
            out[int(k)] = v
        except (TypeError, ValueError):
            raise DatasetError(f"{at}: key {k!r} is not an integer {what}") from None
    return out


def camera_matrix(cam, at: str) -> np.ndarray:
    """float64 ``[3, 3]`` K of one ``scene_camera`` entry: ``cam_K`` (BOP19) or a pinhole
    BOP24 ``cam_model`` (``projection_params`` ``fx, fy, cx, cy``; further parameters must
    be zero). Raises :class:`DatasetError` for both fields at once, a non-pinhole model
    (fisheye, Kannala-Brandt, spherical, ...) or a matrix that is not pinhole intrinsics."""
    if "cam_K" in cam and "cam_model" in cam:
        raise DatasetError(f"{at}: has both 'cam_K' and 'cam_model', expected one")
    if "cam_K" in cam:
        field = "cam_K"
        K = numbers(cam["cam_K"], 9, f"{at}: field cam_K", "9 numbers (3x3 row-major)")
        K = K.reshape(3, 3)
    elif "cam_model" in cam:
        field = "cam_model"
        m = cam["cam_model"]
        if not isinstance(m, dict) or "projection_model_type" not in m or \
                "projection_params" not in m:
            raise DatasetError(f"{at}: cam_model (BOP24 camera format) needs fields "
                               "'projection_model_type' and 'projection_params'")
        kind = str(m["projection_model_type"])
        if kind.lower() not in PINHOLE_CAM_MODELS:
            raise DatasetError(
                f"{at}: cam_model projection_model_type {kind!r} (BOP24 camera format) is "
                "not a pinhole model and cannot be represented by a 3x3 K; supported: "
                "'Pinhole', 'Linear', 'CameraModelType.LINEAR' (params fx, fy, cx, cy); "
                "undistort the images to a pinhole camera first")
        try:
            pp = np.asarray(m["projection_params"], np.float64).reshape(-1)
        except (TypeError, ValueError):
            pp = np.zeros(0)
        if pp.size < 4 or not np.all(np.isfinite(pp)) or np.any(pp[4:] != 0):
            raise DatasetError(f"{at}: cam_model projection_params "
                               f"{m['projection_params']!r:.80}, expected 4 finite numbers "
                               f"fx, fy, cx, cy for a {kind!r} model")
        fx, fy, cx, cy = pp[:4]
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    else:
        raise DatasetError(f"{at}: missing field 'cam_K' (or BOP24 'cam_model'), expected "
                           "cam_K (9 numbers, 3x3 row-major)")
    try:
        check_intrinsics(K, f"{at}: field {field}")
    except ValueError as e:
        raise DatasetError(str(e)) from None
    return K


def scene_camera_entry(entry, at: str, *, require_depth_scale: bool = False):
    """``(K, depth_scale)`` of one ``scene_camera.json`` entry: K float64 ``[3, 3]``
    (:func:`camera_matrix`) and ``depth_scale`` (mm per depth-image unit, > 0; ``None``
    when the entry has none and ``require_depth_scale`` is False)."""
    if not isinstance(entry, dict):
        raise DatasetError(f"{at}: got a {type(entry).__name__}, expected a scene_camera "
                           "entry (an object with cam_K)")
    K = camera_matrix(entry, at)
    if "depth_scale" not in entry:
        if require_depth_scale:
            raise DatasetError(f"{at}: missing field 'depth_scale', expected a positive "
                               "number (mm per depth-PNG unit)")
        return K, None
    ds = numbers(entry["depth_scale"], 1, f"{at}: field depth_scale", "1 number")[0]
    if not ds > 0:
        raise DatasetError(f"{at}: field depth_scale: got {ds:g}, expected a positive number "
                           "(mm per depth-PNG unit)")
    return K, float(ds)


def scene_gt_entry(entry, at: str, *, require_obj_id: bool = True):
    """``(obj_id, R, t)`` of one ``scene_gt.json`` entry: ``obj_id`` an int (``None``, not
    read, when ``require_obj_id`` is False), ``R`` float64 ``[3, 3]``
    (``cam_R_m2c`` row-major, as stored: not checked to be a rotation) and ``t`` float64
    ``[3]`` (``cam_t_m2c``, millimetres)."""
    fields = ("obj_id", "cam_R_m2c", "cam_t_m2c") if require_obj_id else \
        ("cam_R_m2c", "cam_t_m2c")
    if not isinstance(entry, dict):
        raise DatasetError(f"{at}: got a {type(entry).__name__}, expected a scene_gt entry "
                           f"(an object with {', '.join(fields)})")
    for f in fields:
        if f not in entry:
            raise DatasetError(f"{at}: missing field {f!r}, expected "
                               + ("obj_id, " if require_obj_id else "") + GT_FIELDS)
    oid = entry["obj_id"] if require_obj_id else None
    if require_obj_id and (not isinstance(oid, int) or isinstance(oid, bool)):
        raise DatasetError(f"{at}: obj_id {oid!r} is not an integer")
    R = numbers(entry["cam_R_m2c"], 9, f"{at}: field cam_R_m2c", "9 numbers (3x3 row-major)")
    t = numbers(entry["cam_t_m2c"], 3, f"{at}: field cam_t_m2c", "3 numbers (mm)")
    return oid, R.reshape(3, 3), t


def model_box(entry, at: str):
    """``(min, size)`` float64 ``[3]`` (mm) of one ``models_info.json`` entry's
    ``min_x/min_y/min_z`` and ``size_x/size_y/size_z`` (finite, sizes > 0)."""
    if not isinstance(entry, dict):
        raise DatasetError(f"{at}: got a {type(entry).__name__}, expected a models_info "
                           "entry (an object with min_* and size_*)")
    try:
        lo = np.array([entry[f"min_{a}"] for a in "xyz"], np.float64)
        size = np.array([entry[f"size_{a}"] for a in "xyz"], np.float64)
    except KeyError as k:
        raise DatasetError(f"{at}: missing field {k}, expected min_x/min_y/min_z and "
                           "size_x/size_y/size_z (mm)") from None
    except (TypeError, ValueError):
        raise DatasetError(f"{at}: min_*/size_* are not numbers") from None
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(size)) and np.all(size > 0)):
        raise DatasetError(f"{at}: got min {lo.tolist()} / size {size.tolist()} mm, expected "
                           "finite numbers and sizes > 0")
    return lo, size
