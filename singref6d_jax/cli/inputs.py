"""The pose command's inputs: the camera, reference-pose and models-info files
(``--camera``, ``--ref-camera``, ``--ref-pose``, ``--models-info``; BOP entries parsed by
:mod:`singref6d_jax.data.bop_json`), the fields of a pair, and the ``--list`` file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from singref6d_jax.cli.common import _existing, read_depth, read_mask, read_rgb

__all__ = ["read_camera", "read_ref_pose", "read_models_info_box", "CAMERA_HELP"]


CAMERA_HELP = """\
--camera FILE (JSON), one of:
  (a) our pair file: {"K_query": 3x3, "K_ref": 3x3, "T_ref": 4x4}; K pinhole intrinsics
      in pixels ([[fx, s, cx], [0, fy, cy], [0, 0, 1]], fx, fy > 0), T_ref the rigid
      object -> reference-camera pose in METRES (T_ref may be left out when --ref-pose
      gives it);
  (b) a BOP camera: one scene_camera.json entry {"cam_K": 9 numbers row-major,
      "depth_scale": mm per depth-PNG unit (optional)}, or a whole scene_camera.json
      ({"IM_ID": entry, ...}; --im-id picks the query's entry). It is the query's camera,
      and the reference's too unless --ref-camera names another (a whole file: the
      reference's entry is picked by --ref-im-id). A BOP camera needs --ref-pose.
--ref-pose FILE (JSON): the reference pose, one of: a scene_gt.json entry {"cam_R_m2c": 9
  numbers row-major, "cam_t_m2c": 3 numbers in MILLIMETRES, "obj_id": ...}; one image's
  list of entries (--obj-id picks); a whole scene_gt.json ({"IM_ID": [entries]};
  --ref-im-id and --obj-id pick); {"T_ref": 4x4} or a bare 4x4 in METRES.
16-bit depth PNGs are read as value x --depth-scale metres; without --depth-scale the BOP
camera's depth_scale / 1000 (else 0.001, i.e. millimetres)."""

_BOP_CAM_FIELDS = "cam_K (9 numbers row-major) and optionally depth_scale (mm per unit)"


def _json_file(path, flag: str) -> Path:
    """``path`` as a ``Path``; ``FileNotFoundError`` naming ``flag`` unless it is a file."""
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{flag} {p}: file not found" if not p.is_dir() else
                                f"{flag} {p}: is a directory, expected a JSON file")
    return p


def _load_json_file(path, flag: str):
    from singref6d_jax.data.bop_json import load_json

    p = _json_file(path, flag)
    return p, load_json(p, f"{flag} {p}")


def _numbers(v, n: int, where: str, expected: str) -> np.ndarray:
    """:func:`singref6d_jax.data.bop_json.numbers`, NaN / inf left to the rigid-pose and
    intrinsics checks that follow (their messages name the entry)."""
    from singref6d_jax.data.bop_json import numbers

    return numbers(v, n, where, expected, finite=False)


def _is_whole_file(obj) -> bool:
    """A BOP per-scene file: a non-empty object keyed by image ids."""
    return isinstance(obj, dict) and bool(obj) and all(str(k).strip().isdigit() for k in obj)


def _is_camera_entry(obj) -> bool:
    """One ``scene_camera.json`` entry (``cam_K``, or a BOP24 ``cam_model``)."""
    return isinstance(obj, dict) and ("cam_K" in obj or "cam_model" in obj)


def _pick_image(obj: dict, im_id, p, flag: str, id_flag: str, what: str):
    from singref6d_jax.data.bop_json import by_id

    entries = by_id(obj, f"{flag} {p}", "im_id")
    ids = sorted(entries)
    if im_id is None:
        raise ValueError(f"{flag} {p}: a whole {what} ({len(ids)} images, ids "
                         f"{ids[0]}..{ids[-1]}); pass {id_flag} to pick one")
    if int(im_id) not in entries:
        raise ValueError(f"{flag} {p}: {id_flag} {im_id}: no such image, expected one of "
                         f"{ids[:10]}{' ...' if len(ids) > 10 else ''}")
    return entries[int(im_id)]


def _bop_camera(entry, p, flag: str, where: str = "") -> dict:
    """``{"K", "depth_scale_m"}`` from a scene_camera.json entry (``depth_scale`` mm/unit ->
    metres per unit; ``None`` when absent)."""
    from singref6d_jax.data.bop_json import scene_camera_entry

    K, ds = scene_camera_entry(entry, f"{flag} {p}{where}")
    return {"K": K.astype(np.float32), "depth_scale_m": None if ds is None else ds * 1e-3}


def read_camera(path, *, im_id=None, ref_camera=None, ref_im_id=None) -> dict:
    """The cameras of a pair from ``--camera`` (and ``--ref-camera``), as
    :data:`CAMERA_HELP` describes. Returns ``K_query``, ``K_ref`` (float32 3x3), ``T_ref``
    (float32 4x4 metres, or ``None`` when the file does not hold it: BOP cameras) and
    ``depth_scale_query`` / ``depth_scale_ref`` (metres per PNG unit from a BOP
    ``depth_scale``, else ``None``). Errors name the flag, the file and the field."""
    from singref6d_jax.geometry import check_intrinsics, check_rigid_pose

    p, cam = _load_json_file(path, "--camera")
    if isinstance(cam, dict) and ("K_query" in cam or "K_ref" in cam or "T_ref" in cam):
        if ref_camera is not None:
            raise ValueError(f"--ref-camera {ref_camera}: given with --camera {p}, which holds "
                             "K_ref already; expected one of them")
        out = {"T_ref": None, "depth_scale_query": None, "depth_scale_ref": None}
        for k, shape in (("K_query", (3, 3)), ("K_ref", (3, 3)), ("T_ref", (4, 4))):
            if k not in cam:
                if k == "T_ref":
                    continue
                raise ValueError(f"--camera {p}: missing field {k!r}, expected K_query, "
                                 "K_ref (3x3) and T_ref (4x4, metres) (see --help)")
            where = f"--camera {p}: field {k}"
            a = _numbers(cam[k], int(np.prod(shape)), where, f"{shape}").reshape(shape)
            out[k] = check_rigid_pose(a, where) if k == "T_ref" else check_intrinsics(a, where)
        return out
    if _is_camera_entry(cam):
        q = _bop_camera(cam, p, "--camera")
        whole = None
    elif _is_whole_file(cam):
        whole = cam
        q = _bop_camera(_pick_image(cam, im_id, p, "--camera", "--im-id", "scene_camera.json"),
                        p, "--camera", f" (image {im_id})")
    else:
        got = type(cam).__name__ if not isinstance(cam, dict) else \
            "an object with fields " + ", ".join(map(str, list(cam)[:6]))
        raise ValueError(f"--camera {p}: got {got}, expected our pair file (K_query, K_ref, "
                         f"T_ref), a BOP scene_camera.json entry ({_BOP_CAM_FIELDS}) or a "
                         "whole scene_camera.json (see --help)")
    if ref_camera is not None:
        rp, rc = _load_json_file(ref_camera, "--ref-camera")
        if _is_camera_entry(rc):
            r = _bop_camera(rc, rp, "--ref-camera")
        elif _is_whole_file(rc):
            r = _bop_camera(_pick_image(rc, ref_im_id, rp, "--ref-camera", "--ref-im-id",
                                        "scene_camera.json"), rp, "--ref-camera",
                            f" (image {ref_im_id})")
        else:
            raise ValueError(f"--ref-camera {rp}: expected a BOP scene_camera.json entry "
                             f"({_BOP_CAM_FIELDS}) or a whole scene_camera.json")
    elif whole is not None:
        r = _bop_camera(_pick_image(whole, ref_im_id, p, "--camera", "--ref-im-id",
                                    "scene_camera.json"), p, "--camera",
                        f" (image {ref_im_id})")
    else:
        r = q
    return {"K_query": q["K"], "K_ref": r["K"], "T_ref": None,
            "depth_scale_query": q["depth_scale_m"], "depth_scale_ref": r["depth_scale_m"]}


def _gt_entry_pose(e, p, where: str) -> np.ndarray:
    from singref6d_jax.data.bop_json import scene_gt_entry
    from singref6d_jax.geometry import check_rigid_pose

    at = f"--ref-pose {p}{where}"
    _, R, t = scene_gt_entry(e, at, require_obj_id=False)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t * 1e-3
    return check_rigid_pose(T, f"{at}: cam_R_m2c/cam_t_m2c")


def _pick_object(entries: list, obj_id, p, where: str):
    ids = [e.get("obj_id") if isinstance(e, dict) else None for e in entries]
    if obj_id is None:
        if len(entries) == 1:
            return entries[0], ""
        raise ValueError(f"--ref-pose {p}{where}: {len(entries)} objects (obj_id {ids}); "
                         "pass --obj-id to pick one")
    hits = [k for k, i in enumerate(ids) if i is not None and int(i) == int(obj_id)]
    if not hits:
        raise ValueError(f"--ref-pose {p}{where}: --obj-id {obj_id}: not there, expected one "
                         f"of obj_id {ids}")
    if len(hits) > 1:
        raise ValueError(f"--ref-pose {p}{where}: --obj-id {obj_id} appears {len(hits)} "
                         "times (several instances); keep the wanted entry only in a file")
    return entries[hits[0]], f" (obj_id {obj_id})"


def read_ref_pose(path, *, obj_id=None, ref_im_id=None) -> np.ndarray:
    """``T_ref`` (float32 4x4, metres) from ``--ref-pose`` (forms in :data:`CAMERA_HELP`;
    BOP millimetres converted to metres). Errors name the flag, the file and the field."""
    from singref6d_jax.geometry import check_rigid_pose

    p, obj = _load_json_file(path, "--ref-pose")
    if isinstance(obj, dict) and "T_ref" in obj:
        where = f"--ref-pose {p}: field T_ref"
        return check_rigid_pose(_numbers(obj["T_ref"], 16, where, "4x4 (metres)").reshape(4, 4),
                                where)
    if isinstance(obj, list) and len(obj) == 4 and all(isinstance(r, list) for r in obj):
        where = f"--ref-pose {p}"
        return check_rigid_pose(_numbers(obj, 16, where, "4x4 (metres)").reshape(4, 4), where)
    if isinstance(obj, dict) and ("cam_R_m2c" in obj or "cam_t_m2c" in obj):
        return _gt_entry_pose(obj, p, "")
    if isinstance(obj, list) and obj and all(isinstance(e, dict) for e in obj):
        e, where = _pick_object(obj, obj_id, p, "")
        return _gt_entry_pose(e, p, where)
    if _is_whole_file(obj):
        entries = _pick_image(obj, ref_im_id, p, "--ref-pose", "--ref-im-id", "scene_gt.json")
        if not isinstance(entries, list):
            raise ValueError(f"--ref-pose {p} (image {ref_im_id}): got a "
                             f"{type(entries).__name__}, expected a list of scene_gt entries")
        e, where = _pick_object(entries, obj_id, p, f" (image {ref_im_id})")
        return _gt_entry_pose(e, p, f" (image {ref_im_id}){where}")
    raise ValueError(f"--ref-pose {p}: got a JSON {type(obj).__name__}, expected a scene_gt "
                     "entry (cam_R_m2c, cam_t_m2c in mm), a list of them, a whole "
                     "scene_gt.json, {\"T_ref\": 4x4} or a bare 4x4 in metres (see --help)")


def _read_camera(path) -> dict:
    """``K_query``, ``K_ref``, ``T_ref`` of our pair file (``--camera`` form (a)); ``T_ref``
    is required here."""
    out = read_camera(path)
    if out["T_ref"] is None:
        raise ValueError(f"--camera {path}: missing field 'T_ref', expected K_query, K_ref "
                         "(3x3) and T_ref (4x4, metres) (or give --ref-pose)")
    return {k: out[k] for k in ("K_query", "K_ref", "T_ref")}


def read_models_info_box(path, obj_id) -> np.ndarray:
    """Object-frame box ``[[min_x, min_y, min_z], [max_x, ...]]`` in metres of ``obj_id`` from
    a BOP ``models_info.json`` (``min_*``, ``size_*`` in mm)."""
    from singref6d_jax.data.bop_json import by_id, model_box

    p, info = _load_json_file(path, "--models-info")
    entries = by_id(info, f"--models-info {p}", "obj_id")
    if int(obj_id) not in entries:
        raise ValueError(f"--models-info {p}: --obj-id {obj_id}: not there, expected one of "
                         f"{sorted(entries)[:10]}")
    lo, size = model_box(entries[int(obj_id)], f"--models-info {p}: obj_id {obj_id}")
    return np.stack([lo, lo + size]) * 1e-3


# fields of a pair: the pose flags, and the keys of a --list entry
PAIR_FILES = ("query", "ref", "query_mask", "ref_mask", "camera", "ref_camera", "ref_pose",
              "query_depth", "ref_depth")
PAIR_IDS = ("scene_id", "im_id", "obj_id", "ref_im_id")
DEFAULT_IDS = {"scene_id": 0, "im_id": 0, "obj_id": 1}     # for the BOP CSV when not given


def _depth_scale(flag_value, from_camera, side: str, cam_file) -> float:
    if flag_value is None:
        return 0.001 if from_camera is None else from_camera
    if from_camera is not None and abs(flag_value - from_camera) > 1e-9 * max(1.0, from_camera):
        raise ValueError(f"--depth-scale: got {flag_value:g} m per unit, but --camera "
                         f"{cam_file} gives the {side} depth_scale {from_camera * 1e3:g} mm "
                         f"per unit = {from_camera:g} m; expected one of them (or equal)")
    return float(flag_value)


# what each file of a pair is, for the readers' not-found errors (the rest are JSON files)
_PAIR_FILE_KINDS = {"query": "image", "ref": "image", "query_mask": "mask", "ref_mask": "mask",
                    "query_depth": "depth", "ref_depth": "depth"}


def _check_pair_files(items) -> None:
    """Every file the pairs name exists (the readers' errors, raised before JAX is imported
    or any weights are loaded, so that a typo in a list's last pair costs no run)."""
    for item in items:
        for k in PAIR_FILES:
            if item.get(k):
                if k in _PAIR_FILE_KINDS:
                    _existing(item[k], _PAIR_FILE_KINDS[k])
                else:
                    _json_file(item[k], "--" + k.replace("_", "-"))


def _pair_batch(item: dict, depth_scale, need_depth: bool) -> dict:
    for f in ("query", "ref", "query_mask", "ref_mask", "camera"):
        if not item.get(f):
            raise ValueError(f"{f}: missing, expected a file (--{f.replace('_', '-')} or the "
                             f"list entry's {f!r})")
    q = read_rgb(item["query"])
    r = read_rgb(item["ref"])
    b = {"query_rgb": q[None], "ref_rgb": r[None],
         "query_mask": read_mask(item["query_mask"], q.shape[:2])[None],
         "ref_mask": read_mask(item["ref_mask"], r.shape[:2])[None]}
    cam = read_camera(item["camera"], im_id=item.get("im_id"), ref_camera=item.get("ref_camera"),
                      ref_im_id=item.get("ref_im_id"))
    T_ref = cam["T_ref"]
    if item.get("ref_pose"):
        if T_ref is not None:
            raise ValueError(f"--ref-pose {item['ref_pose']}: given with --camera "
                             f"{item['camera']}, which holds T_ref already; expected one of "
                             "them")
        T_ref = read_ref_pose(item["ref_pose"], obj_id=item.get("obj_id"),
                              ref_im_id=item.get("ref_im_id"))
    if T_ref is None:
        raise ValueError(f"--ref-pose: missing; --camera {item['camera']} holds no T_ref, "
                         "expected the reference pose (a scene_gt.json entry or a 4x4 in "
                         "metres, see --help)")
    b.update(K_query=cam["K_query"][None], K_ref=cam["K_ref"][None], T_ref=T_ref[None])
    for side, img in (("query", q), ("ref", r)):
        f = item.get(f"{side}_depth")
        if f:
            scale = _depth_scale(depth_scale, cam[f"depth_scale_{side}"], side, item["camera"])
            b[f"{side}_depth"] = read_depth(f, img.shape[:2], scale)[None]
        elif need_depth:
            raise ValueError(f"{side}_depth: missing, expected a depth file (or pass "
                             "--depth-weights for the learned depth)")
    return b


def _read_list(path) -> list:
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"--list {p}: file not found")
    text = p.read_text()
    try:
        if text.lstrip().startswith("["):
            items = json.loads(text)
        else:
            items = [json.loads(line) for line in text.splitlines() if line.strip()]
    except json.JSONDecodeError as e:
        raise ValueError(f"--list {p}: invalid JSON / JSON-lines ({e})") from None
    known = set(PAIR_FILES) | set(PAIR_IDS)
    for k, it in enumerate(items):
        if not isinstance(it, dict):
            raise ValueError(f"--list {p}: entry {k} is a {type(it).__name__}, expected an "
                             "object with the pair's fields (" + ", ".join(PAIR_FILES) + ")")
        extra = sorted(set(it) - known)
        if extra:
            raise ValueError(f"--list {p}: entry {k}: unknown field(s) {extra}, expected "
                             + ", ".join(sorted(known)))
    if not items:
        raise ValueError(f"--list {p}: no pairs in it")
    return items


def _ids(item: dict) -> dict:
    out = {}
    for k, default in DEFAULT_IDS.items():
        v = item.get(k)
        if v is None:
            out[k] = default
            continue
        try:
            out[k] = int(v)
        except (TypeError, ValueError):
            raise ValueError(f"{k}: got {v!r}, expected an integer id") from None
        if out[k] < 0:
            raise ValueError(f"{k}: got {out[k]}, expected an id >= 0")
    return out
