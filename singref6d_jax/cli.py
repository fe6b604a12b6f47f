"""Command line: ``python -m singref6d_jax {pose,depth,match,demo,weights}`` (also ``singref6d``).

* ``pose``: query + reference images, their mask PNGs and the cameras (``--camera``: our
  pair JSON with ``K_query``, ``K_ref`` 3x3 and ``T_ref`` 4x4 metres, or a BOP
  ``scene_camera.json`` entry / whole file; ``--ref-pose``: a BOP ``scene_gt.json`` entry /
  list / whole file (mm) or a 4x4 in metres; :data:`CAMERA_HELP`) -> a JSON with
  ``T_query`` (metres), ``R``/``t`` in BOP units (mm), ``valid``, ``status`` (why a pose is
  invalid, :mod:`singref6d_jax.status`), ``confidence``/``score``, counts, ids and timings;
  ``--out-csv`` BOP results rows, ``--viz`` a figure; ``--list FILE`` runs many pairs (a
  JSON list or JSON-lines file of objects with the flags' names) with a progress bar.
* ``depth``: an image -> ``.npy`` (metres) + a colour PNG with a scale bar.
* ``match``: an image pair -> ``.npz`` (the padded matches) + a PNG of the matches.
* ``demo``: the synthetic demo.
* ``weights``: ``list`` the named pretrained checkpoints, ``fetch NAME...`` (download +
  convert into the cache, prints the paths), ``convert FILE [--kind K] [--out OUT.npz]``
  (:mod:`singref6d_jax.weights`).

``--depth-weights`` / ``--loftr-weights`` take a converted ``.npz``, an official file
(converted once into the cache), a registry name (``weights list``) or
``hf://owner/repo/file[@rev]``. Without ``--depth-weights`` the pipeline needs depth files (oracle depth); without
``--loftr-weights`` it matches with SIFT. JAX's persistent compilation cache is enabled, so
repeated runs do not recompile.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["main", "build_parser", "read_rgb", "read_mask", "read_depth", "read_camera",
           "read_ref_pose", "read_models_info_box", "CAMERA_HELP"]


def _enable_compilation_cache():
    """JAX's persistent compilation cache, so repeated CLI runs don't recompile: in
    ``SINGREF6D_JAX_CACHE`` (default ``~/.cache/singref6d_jax/xla``), programs that compile in
    0.5 s or more unless ``JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS`` says otherwise."""
    import jax

    path = os.environ.get("SINGREF6D_JAX_CACHE", os.path.expanduser("~/.cache/singref6d_jax/xla"))
    try:
        jax.config.update("jax_compilation_cache_dir", path)
        if "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS" not in os.environ:
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    except Exception as e:  # an old jax without the option: run uncached
        print(f"note: persistent compilation cache unavailable ({e})", file=sys.stderr)


def _existing(path, what: str) -> Path:
    """``path`` as a ``Path``; ``FileNotFoundError("<what> not found: <path>")`` if it does
    not exist."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{what} not found: {p}")
    return p


def read_rgb(path) -> np.ndarray:
    """uint8 RGB ``[H, W, 3]`` from an image file."""
    import cv2

    p = _existing(path, "image")
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{p}: could not be decoded as an image")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_mask(path, hw) -> np.ndarray:
    """bool ``[H, W]`` from a mask PNG (non-zero = object)."""
    import cv2

    p = _existing(path, "mask")
    m = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise ValueError(f"{p}: could not be decoded as an image")
    if m.ndim == 3:
        m = m.max(axis=-1)
    if m.shape != tuple(hw):
        raise ValueError(f"{p}: got mask shape {m.shape}, expected {tuple(hw)} (the image's)")
    return m > 0


def read_depth(path, hw, depth_scale: float = 0.001) -> np.ndarray:
    """float32 metres ``[H, W]`` from ``.npy`` (metres) or a 16-bit PNG (``value * depth_scale``
    metres; 0.001 for millimetres)."""
    import cv2

    p = _existing(path, "depth")
    if p.suffix == ".npy":
        d = np.load(p, allow_pickle=False).astype(np.float32)
    else:
        raw = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if raw is None:
            raise ValueError(f"{p}: could not be decoded as an image")
        d = raw.astype(np.float32) * depth_scale
    if d.shape != tuple(hw):
        raise ValueError(f"{p}: got depth shape {d.shape}, expected {tuple(hw)} (the image's)")
    return d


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
    p = _json_file(path, flag)
    try:
        return p, json.loads(p.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{flag} {p}: invalid JSON ({e})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{flag} {p}: not a text (JSON) file") from None


def _numbers(v, n: int, where: str, expected: str) -> np.ndarray:
    try:
        a = np.asarray(v, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{where}: is not an array of numbers, expected {expected}") from None
    if a.dtype == object or a.size != n:
        raise ValueError(f"{where}: has {a.size if a.dtype != object else '?'} numbers, "
                         f"expected {expected}")
    return a.reshape(-1)


def _is_whole_file(obj) -> bool:
    """A BOP per-scene file: a non-empty object keyed by image ids."""
    return isinstance(obj, dict) and bool(obj) and all(str(k).strip().isdigit() for k in obj)


def _pick_image(obj: dict, im_id, p, flag: str, id_flag: str, what: str):
    ids = sorted(int(k) for k in obj)
    if im_id is None:
        raise ValueError(f"{flag} {p}: a whole {what} ({len(ids)} images, ids "
                         f"{ids[0]}..{ids[-1]}); pass {id_flag} to pick one")
    key = {int(k): k for k in obj}.get(int(im_id))
    if key is None:
        raise ValueError(f"{flag} {p}: {id_flag} {im_id}: no such image, expected one of "
                         f"{ids[:10]}{' ...' if len(ids) > 10 else ''}")
    return obj[key]


def _bop_camera(entry, p, flag: str, where: str = "") -> dict:
    """``{"K", "depth_scale_m"}`` from a scene_camera.json entry (``depth_scale`` mm/unit ->
    metres per unit; ``None`` when absent)."""
    from singref6d_jax.geometry import check_intrinsics

    at = f"{flag} {p}{where}"
    if not isinstance(entry, dict) or "cam_K" not in entry:
        raise ValueError(f"{at}: missing field 'cam_K', expected {_BOP_CAM_FIELDS}")
    K = _numbers(entry["cam_K"], 9, f"{at}: field cam_K", "9 numbers (3x3 row-major)")
    out = {"K": check_intrinsics(K.reshape(3, 3), f"{at}: field cam_K"), "depth_scale_m": None}
    if "depth_scale" in entry:
        ds = _numbers(entry["depth_scale"], 1, f"{at}: field depth_scale", "1 number")[0]
        if not (np.isfinite(ds) and ds > 0):
            raise ValueError(f"{at}: field depth_scale: got {ds:g}, expected a positive number "
                             "(mm per depth-PNG unit)")
        out["depth_scale_m"] = float(ds) * 1e-3
    return out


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
    if isinstance(cam, dict) and "cam_K" in cam:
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
        if isinstance(rc, dict) and "cam_K" in rc:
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
    from singref6d_jax.geometry import check_rigid_pose

    at = f"--ref-pose {p}{where}"
    for f in ("cam_R_m2c", "cam_t_m2c"):
        if f not in e:
            raise ValueError(f"{at}: missing field {f!r}, expected cam_R_m2c (9 numbers "
                             "row-major) and cam_t_m2c (3 numbers, mm)")
    T = np.eye(4)
    T[:3, :3] = _numbers(e["cam_R_m2c"], 9, f"{at}: field cam_R_m2c",
                         "9 numbers (3x3 row-major)").reshape(3, 3)
    T[:3, 3] = _numbers(e["cam_t_m2c"], 3, f"{at}: field cam_t_m2c", "3 numbers (mm)") * 1e-3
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
    p, info = _load_json_file(path, "--models-info")
    if not isinstance(info, dict):
        raise ValueError(f"--models-info {p}: got a JSON {type(info).__name__}, expected an "
                         "object keyed by obj_id")
    e = {str(k).strip(): v for k, v in info.items()}.get(str(int(obj_id)))
    if not isinstance(e, dict):
        raise ValueError(f"--models-info {p}: --obj-id {obj_id}: not there, expected one of "
                         f"{sorted(info)[:10]}")
    try:
        lo = np.array([e[f"min_{a}"] for a in "xyz"], np.float64)
        size = np.array([e[f"size_{a}"] for a in "xyz"], np.float64)
    except KeyError as k:
        raise ValueError(f"--models-info {p}: obj_id {obj_id}: missing field {k}, expected "
                         "min_x/min_y/min_z and size_x/size_y/size_z (mm)") from None
    except (TypeError, ValueError):
        raise ValueError(f"--models-info {p}: obj_id {obj_id}: min_*/size_* are not numbers")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(size)) and np.all(size > 0)):
        raise ValueError(f"--models-info {p}: obj_id {obj_id}: got min {lo.tolist()} / size "
                         f"{size.tolist()} mm, expected finite numbers and sizes > 0")
    return np.stack([lo, lo + size]) * 1e-3


def _add_weight_args(p, depth_scale: bool = True):
    p.add_argument("--depth-weights", default=None, metavar="WEIGHTS",
                   help="Depth-Anything-V2 weights for the learned depth: a converted .npz, an "
                        "official .pth/.safetensors (converted once into the cache), a name "
                        "from 'singref6d weights list' (e.g. dav2-metric-hypersim-vits) or "
                        "hf://owner/repo/file[@rev]; without it the given depth files are "
                        "used (oracle depth)")
    p.add_argument("--scaler-ckpt", default=None, metavar="SCALER",
                   help="trained token scalers: the scaler.npz written by scripts/train.py or "
                        "its run directory (needs --depth-weights; default: untrained "
                        "scalers, i.e. plain DAv2)")
    p.add_argument("--loftr-weights", default=None, metavar="WEIGHTS",
                   help="LoFTR weights, in the same forms (e.g. loftr-outdoor); default: SIFT "
                        "matching")
    p.add_argument("--depth-prior", action="store_true",
                   help="refine the learned depth with the given raw depth files")
    p.add_argument("--precision", default="auto", choices=("auto", "float32", "bfloat16"),
                   help="compute dtype of the learned networks (DAv2, token scalers, LoFTR): "
                        "auto (default: bfloat16 mixed precision where the hardware has native "
                        "bf16 -- GPUs, AMX / AVX512-BF16 CPUs -- float32 elsewhere), float32 "
                        "or bfloat16; geometry and pose are float32 always")
    if depth_scale:
        p.add_argument("--depth-scale", type=float, default=None, metavar="M_PER_UNIT",
                       help="metres per unit of 16-bit depth PNGs (default: a BOP camera's "
                            "depth_scale / 1000, else 0.001 = millimetres); .npy depth is "
                            "metres")


def _pipeline(args):
    from singref6d_jax.params import load_params

    params, config = load_params(args.depth_weights, args.scaler_ckpt, args.loftr_weights,
                                 depth_prior=args.depth_prior)
    config = config.replace(precision=args.precision)
    if getattr(args, "depth_error", None) is not None:
        config = config.replace(depth_error=args.depth_error)
    return params, config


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


def _viz_path(path, k: int, many: bool) -> Path:
    p = Path(path)
    return p.with_name(f"{p.stem}_{k:03d}{p.suffix or '.png'}") if many else p


def _cmd_pose(args) -> int:
    flags = {k: getattr(args, k) for k in PAIR_FILES + PAIR_IDS}
    if args.list:
        items = [{**{k: v for k, v in flags.items() if v is not None and k in PAIR_IDS
                     + ("camera", "ref_camera", "ref_pose")}, **it}
                 for it in _read_list(args.list)]
    else:
        missing = [f for f in ("query", "ref", "query_mask", "ref_mask", "camera")
                   if flags[f] is None]
        if missing:
            raise ValueError("pose: missing " + ", ".join("--" + m.replace("_", "-") for m in missing)
                             + " (or give --list FILE)")
        items = [flags]
    _check_pair_files(items)                  # fail before loading any weights
    if args.models_info:
        read_models_info_box(args.models_info, _ids(items[0])["obj_id"])
    _enable_compilation_cache()
    import jax
    from tqdm import tqdm

    from singref6d_jax.pipeline import infer

    params, config = _pipeline(args)
    results = []
    for k, item in enumerate(tqdm(items, disable=len(items) < 2, desc="pairs")):
        t0 = time.perf_counter()
        b = _pair_batch(item, args.depth_scale, config.depth == "oracle")
        t1 = time.perf_counter()
        out = jax.block_until_ready(infer(params, b, config))
        t2 = time.perf_counter()
        rec = _pose_result(item, out, config, {"read_s": t1 - t0, "infer_s": t2 - t1})
        results.append(rec)
        if args.viz:
            ib = read_models_info_box(args.models_info, rec["obj_id"]) if args.models_info \
                else None
            rec["viz"] = str(_write_viz(_viz_path(args.viz, k, bool(args.list)), b, out, rec, ib,
                                        config))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results[0] if not args.list else results, indent=2))
    for line in _pose_report(results, bool(args.list)):
        print(line)
    print(f"wrote {args.out}")
    if args.out_csv:
        n = _write_csv(args.out_csv, results)
        print(f"wrote {args.out_csv} ({n} valid estimate{'s' if n != 1 else ''} of "
              f"{len(results)})")
    if args.viz:
        print("wrote " + ", ".join(r["viz"] for r in results))
    return 0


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


def _write_csv(path, results: list) -> int:
    """BOP results rows (:func:`singref6d_jax.evaluate.write_bop_csv`) of the valid poses;
    ``time`` is BOP's per-image time, which the writer sums over every pair (valid or not)
    of that (scene_id, im_id) from each pair's read + inference seconds."""
    from singref6d_jax.evaluate import write_bop_csv

    recs = [{"scene_id": r["scene_id"], "im_id": r["im_id"], "obj_id": r["obj_id"],
             "score": r["score"], "valid": r["valid"], "T_est": r["T_query"],
             "time_s": r["timings"]["read_s"] + r["timings"]["infer_s"]} for r in results]
    return write_bop_csv(str(path), recs)


def _pose_result(item: dict, out: dict, config, timings: dict) -> dict:
    """The JSON record of one pair: ``valid``, ``status`` (a name of
    :data:`~singref6d_jax.status.STATUS_NAMES`; ``"ok"`` exactly when valid), ``confidence``
    in [0, 1] (0 when not valid) and ``score`` (= confidence, the BOP score), ``T_query``
    (4x4, metres; where not valid: a placeholder equal to ``T_ref``, not an estimate),
    ``R`` (9 numbers row-major) and ``t`` (mm) in BOP units (``None`` where not valid),
    ``T_q2r``, match and inlier counts, ids, timings (seconds), the depth and matcher used."""
    from singref6d_jax.status import status_name

    valid = bool(np.asarray(out["valid"])[0])
    T = np.asarray(out["T_query"][0], np.float64)
    conf = float(np.asarray(out["confidence"])[0])
    return {"query": item["query"], "ref": item["ref"], **_ids(item),
            "valid": valid,
            "status": status_name(np.asarray(out["status"])[0]),
            "confidence": conf, "score": conf,
            "T_query": T.tolist(),
            "R": T[:3, :3].reshape(-1).tolist() if valid else None,
            "t": (T[:3, 3] * 1000.0).tolist() if valid else None,
            "T_q2r": np.asarray(out["T_q2r"][0]).tolist(),
            "scale_q2r": float(np.asarray(out["scale_q2r"])[0]),
            "num_matches": int(np.sum(np.asarray(out["matches"].valid[0]))),
            "num_inliers": int(np.asarray(out["num_inliers"])[0]),
            "timings": {k: round(float(v), 6) for k, v in timings.items()},
            "depth": config.depth, "matcher": config.matcher}


def _write_viz(path: Path, b: dict, out: dict, rec: dict, box, config) -> Path:
    """The pair's figure (:func:`singref6d_jax.viz.pose_figure`): matches (inliers green,
    outliers grey), masks, the boxes at ``T_ref`` (reference) and ``T_query`` (query, valid
    poses only) and the query's ROI-crop depth. The box: ``box`` (``--models-info``) or the
    reference's visible points back-projected with the depth the pipeline used."""
    from singref6d_jax.viz import crop_mask, pose_figure, visible_bounds

    s = int(np.asarray(out["depth_ref"]).shape[-1])
    dq, dr = np.asarray(out["depth_query"][0]), np.asarray(out["depth_ref"][0])
    mq = crop_mask(b["query_mask"][0], np.asarray(out["box_query"][0]), s)
    mr = crop_mask(b["ref_mask"][0], np.asarray(out["box_ref"][0]), s)
    if box is None:
        box = visible_bounds(dr, np.asarray(out["K_ref_crop"][0]), mr, b["T_ref"][0])
    m = out["matches"]
    head = f"{Path(rec['query']).name}: "
    title = (head + f"pose ok, confidence {rec['confidence']:.2f}, {rec['num_inliers']} "
             f"inliers" if rec["valid"] else head + f"pose invalid ({rec['status']}), no pose "
             "estimated")
    pose_figure(path, b["query_rgb"][0], b["ref_rgb"][0], np.asarray(m.kpts0[0]),
                np.asarray(m.kpts1[0]), np.asarray(m.valid[0]), np.asarray(out["inliers"][0]),
                box, b["K_query"][0], None, np.asarray(rec["T_query"]) if rec["valid"] else None,
                depth_query=dq, title=title, status=rec["status"], confidence=rec["confidence"],
                query_mask=b["query_mask"][0], ref_mask=b["ref_mask"][0], T_ref=b["T_ref"][0],
                K_ref=b["K_ref"][0], depth_mask=mq,
                depth_title=f"query depth, {s}x{s} ROI crop ({config.depth})")
    return path


def _pose_report(results: list, many: bool) -> list:
    """Printed lines: each pair's status (with its confidence when valid; for a failed pair
    only why it failed), then for ``--list`` the valid count and the failures by status."""
    from singref6d_jax.status import STATUS_NAMES

    lines = []
    for k, r in enumerate(results):
        who = f"pair {k} ({r['query']})" if many else "pose"
        if r["valid"]:
            lines.append(f"{who}: ok, confidence {r['confidence']:.3f} "
                         f"({r['num_inliers']} inliers of {r['num_matches']} matches)")
        else:
            lines.append(f"{who}: invalid: {r['status']} (no pose estimated; T_query is a "
                         "placeholder)")
    ok = sum(r["valid"] for r in results)
    lines.append(f"{ok}/{len(results)} poses valid")
    fails = {n: sum(r["status"] == n for r in results if not r["valid"])
             for n in STATUS_NAMES[1:]}
    if any(fails.values()):
        lines.append("failures by status: " + ", ".join(f"{n} {c}" for n, c in fails.items()
                                                         if c))
    return lines


def _cmd_depth(args) -> int:
    from singref6d_jax.models import singref_depth as sd
    from singref6d_jax.viz import save_depth_png

    params, config = _pipeline(args)
    if config.depth != "learned":
        raise ValueError("depth: --depth-weights is required (a converted DAv2 .npz)")
    rgb = read_rgb(args.image)
    depth = np.asarray(sd.predict_depth({"depth": params["depth"], "scaler": params["scaler"]},
                                        config.depth_model, rgb))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stem = Path(args.image).stem
    np.save(out / f"{stem}_depth.npy", depth.astype(np.float32))
    save_depth_png(out / f"{stem}_depth.png", depth, f"{stem}: predicted depth")
    print(f"depth {depth.min():.3f}..{depth.max():.3f} m; wrote {out / (stem + '_depth.npy')} "
          f"and {out / (stem + '_depth.png')}")
    return 0


def _cmd_match(args) -> int:
    import matplotlib.figure

    from singref6d_jax.viz import draw_matches

    q, r = read_rgb(args.query), read_rgb(args.ref)
    mq = read_mask(args.query_mask, q.shape[:2]) if args.query_mask else np.ones(q.shape[:2], bool)
    mr = read_mask(args.ref_mask, r.shape[:2]) if args.ref_mask else np.ones(r.shape[:2], bool)
    if args.loftr_weights:
        from singref6d_jax.models.loftr import loftr

        from singref6d_jax.weights import resolve_weights

        params, cfg = loftr.load(resolve_weights(args.loftr_weights, "loftr"))
        if cfg.depth_fusion != "none":
            if not (args.query_depth and args.ref_depth):
                raise ValueError("match: depth-aware LoFTR needs --query-depth and --ref-depth "
                                 "(or convert the weights with plain fusion)")
            d0 = read_depth(args.query_depth, q.shape[:2], args.depth_scale)[None]
            d1 = read_depth(args.ref_depth, r.shape[:2], args.depth_scale)[None]
        else:
            d0 = d1 = None
        m = loftr.match(params, cfg, q[None], r[None], mq[None], mr[None], d0, d1,
                        convert_rgb=True)
        m = type(m)(*(np.asarray(a[0]) for a in m))
        name = "loftr"
    else:
        from singref6d_jax.matching.sift import sift_match

        m = sift_match(q, r, mq, mr)
        name = "sift"
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    np.savez(out / "matches.npz", kpts0=np.asarray(m.kpts0), kpts1=np.asarray(m.kpts1),
             score=np.asarray(m.score), valid=np.asarray(m.valid))
    fig = matplotlib.figure.Figure(figsize=(12, 5))
    draw_matches(fig.add_subplot(1, 1, 1), q, r, np.asarray(m.kpts0), np.asarray(m.kpts1),
                 np.asarray(m.valid), title=f"{int(np.sum(m.valid))} {name} matches")
    fig.tight_layout()
    fig.savefig(out / "matches.png", dpi=90)
    print(f"{int(np.sum(m.valid))} {name} matches; wrote {out / 'matches.npz'} and "
          f"{out / 'matches.png'}")
    return 0


POSE_EPILOG = CAMERA_HELP + """

Output (--out, JSON; a list for --list): per pair "valid", "status" ("ok" or why it failed,
see singref6d_jax/status.py), "confidence" and "score" (the same, in [0, 1]), "T_query"
(4x4 object -> query camera, metres; for an invalid pair a placeholder equal to T_ref),
"R" (9 numbers row-major) and "t" (mm) in BOP units (null when invalid), "scale_q2r" (the
relative scale of the query depth to the reference depth estimated with the pose when a
depth error is modelled, see --depth-error; 1 otherwise), "num_matches", "num_inliers",
"timings" (seconds: read_s, infer_s; the first pair of an image size
includes XLA compilation), "scene_id"/"im_id"/"obj_id" (defaults 0/0/1).
--out-csv writes the valid poses as BOP results rows (scene_id,im_id,obj_id,score,R,t,time;
time = the summed seconds of all pairs of that image).

examples:
  singref6d pose --query q.png --ref r.png --query-mask qm.png --ref-mask rm.png \\
      --camera cam.json --query-depth qd.png --ref-depth rd.png --out pose.json --viz pose.png
  singref6d pose --query 000005.png --ref 000001.png --query-mask qm.png --ref-mask rm.png \\
      --camera scene_camera.json --im-id 5 --ref-im-id 1 --ref-pose scene_gt.json \\
      --obj-id 3 --scene-id 2 --depth-weights dav2-metric-hypersim-vits \\
      --loftr-weights loftr-outdoor --out-csv singref6d_tyol-test.csv
  singref6d pose --list pairs.jsonl --out poses.json --out-csv results.csv
"""

DEPTH_EPILOG = """\
Writes OUT/STEM_depth.npy (float32 metres) and OUT/STEM_depth.png (colour map + scale bar).

examples:
  singref6d depth image.png --depth-weights dav2-metric-hypersim-vits
  singref6d depth image.png --depth-weights dav2_vits.npz --scaler-ckpt runs/tyol --out out/
"""

MATCH_EPILOG = """\
Writes OUT/matches.npz (kpts0, kpts1 [N, 2] pixels (u, v), score, valid [N]) and
OUT/matches.png.

examples:
  singref6d match q.png r.png --query-mask qm.png --ref-mask rm.png          # SIFT
  singref6d match q.png r.png --query-mask qm.png --ref-mask rm.png \\
      --loftr-weights loftr-outdoor --query-depth qd.png --ref-depth rd.png
"""

DEMO_EPILOG = """\
Renders a synthetic textured object twice (reference, and the query rotated by --angle
about --axis), estimates the query pose and writes OUT/result.json and OUT/demo.png.

examples:
  singref6d demo
  singref6d demo --object mug --axis y --angle 45 --out outputs/mug
"""

WEIGHTS_EPILOG = """\
examples:
  singref6d weights list
  singref6d weights fetch dav2-metric-hypersim-vits loftr-outdoor
  singref6d weights convert depth_anything_v2_metric_hypersim_vits.pth
  singref6d weights convert loftr_outdoor.ckpt --kind loftr --out loftr_outdoor.npz
"""

# help texts for the weights subcommands' arguments that singref6d_jax.weights leaves
# without one (filled in here, keyed by (subcommand, dest))
_WEIGHTS_HELP = {
    ("convert", "file"): "official checkpoint file (.pth, .pt, .ckpt, .safetensors, .bin)",
}


def _add_pair_args(p):
    g = p.add_argument_group("one pair")
    for f, what in (("query", "query RGB image"), ("ref", "reference RGB image"),
                    ("query_mask", "query object mask PNG (non-zero = object)"),
                    ("ref_mask", "reference object mask PNG (non-zero = object)")):
        g.add_argument("--" + f.replace("_", "-"), dest=f, default=None, metavar="FILE",
                       help=what)
    g.add_argument("--camera", default=None, metavar="FILE",
                   help="cameras: our pair JSON (K_query, K_ref, T_ref) or a BOP "
                        "scene_camera.json (entry or whole file); formats below")
    g.add_argument("--ref-camera", default=None, metavar="FILE",
                   help="the reference's BOP camera when it differs from --camera's (entry "
                        "or whole scene_camera.json with --ref-im-id)")
    g.add_argument("--ref-pose", default=None, metavar="FILE",
                   help="reference pose: BOP scene_gt entry / list / whole file "
                        "(cam_R_m2c, cam_t_m2c in mm) or a 4x4 in metres; formats below")
    g.add_argument("--query-depth", default=None, metavar="FILE",
                   help="query depth: .npy (metres) or 16-bit PNG (see --depth-scale); needed "
                        "without --depth-weights, the raw depth for --depth-prior")
    g.add_argument("--ref-depth", default=None, metavar="FILE",
                   help="reference depth, as --query-depth")
    ids = p.add_argument_group("BOP ids (the CSV rows; picking entries of whole BOP files)")
    ids.add_argument("--scene-id", type=int, default=None, help="scene id (default 0)")
    ids.add_argument("--im-id", type=int, default=None,
                     help="query image id: picks --camera's entry of a whole "
                          "scene_camera.json (default 0 in the outputs)")
    ids.add_argument("--obj-id", type=int, default=None,
                     help="object id: picks the --ref-pose entry and the --models-info box "
                          "(default 1 in the outputs)")
    ids.add_argument("--ref-im-id", type=int, default=None,
                     help="reference image id: picks the entries of a whole scene_camera.json "
                          "/ scene_gt.json for the reference")


def build_parser() -> argparse.ArgumentParser:
    """The ``singref6d`` argument parser (every option documented; examples in each
    subcommand's ``--help``)."""
    from singref6d_jax.demo import add_demo_args
    from singref6d_jax.weights import add_weights_args

    fmt = argparse.RawDescriptionHelpFormatter
    ap = argparse.ArgumentParser(prog="singref6d", description=__doc__.split("\n\n")[0],
                                 formatter_class=fmt,
                                 epilog="run 'singref6d COMMAND --help' for a command's "
                                        "options and examples")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND",
                            help="pose, depth, match, demo or weights")

    p = sub.add_parser("pose", help="query pose from a query/reference pair",
                       description="Estimate the query's 6D pose from a query/reference "
                                   "pair (or many, --list).",
                       formatter_class=fmt, epilog=POSE_EPILOG)
    _add_pair_args(p)
    p.add_argument("--list", default=None, metavar="FILE",
                   help="many pairs: a JSON list or JSON-lines file of objects with the pair "
                        "fields (query, ref, query_mask, ref_mask, camera, ref_camera, "
                        "ref_pose, query_depth, ref_depth, scene_id, im_id, obj_id, "
                        "ref_im_id); flags given here are the entries' defaults")
    p.add_argument("--out", default="outputs/pose.json", metavar="JSON",
                   help="output JSON (default outputs/pose.json)")
    p.add_argument("--out-csv", default=None, metavar="CSV",
                   help="also write the valid poses as BOP results rows "
                        "(METHOD_DATASET-SPLIT.csv for the BOP toolkit)")
    p.add_argument("--viz", default=None, metavar="PNG",
                   help="draw matches (inliers green, outliers grey), masks and projected "
                        "3-D boxes to PNG (with --list: PNG_000.png, ...)")
    p.add_argument("--models-info", default=None, metavar="JSON",
                   help="BOP models_info.json: --viz draws --obj-id's model box (min_*, "
                        "size_* mm) instead of the box of the reference's back-projected "
                        "visible points")
    p.add_argument("--depth-error", type=float, default=None, metavar="FRACTION",
                   help="relative depth error the pose stage models (inlier threshold and "
                        "dense-check tolerance grow with it; a relative scale is estimated "
                        "with the pose); default 0.03 with --depth-weights (predicted "
                        "depth), 0 for given depth files")
    _add_weight_args(p)

    p = sub.add_parser("depth", help="metric depth of an image", formatter_class=fmt,
                       description="Metric depth (metres) of one image with the learned "
                                   "depth model.", epilog=DEPTH_EPILOG)
    p.add_argument("image", help="RGB image file")
    p.add_argument("--out", default="outputs/depth", metavar="DIR",
                   help="output folder (default outputs/depth)")
    _add_weight_args(p, depth_scale=False)

    p = sub.add_parser("match", help="matches between two images", formatter_class=fmt,
                       description="Matches between a query and a reference image (SIFT, or "
                                   "LoFTR with --loftr-weights), inside the masks.",
                       epilog=MATCH_EPILOG)
    p.add_argument("query", help="query RGB image")
    p.add_argument("ref", help="reference RGB image")
    for f, what in (("query_mask", "query mask PNG (default: the whole image)"),
                    ("ref_mask", "reference mask PNG (default: the whole image)"),
                    ("query_depth", "query depth (.npy metres or 16-bit PNG), for "
                                    "depth-aware LoFTR"),
                    ("ref_depth", "reference depth, as --query-depth")):
        p.add_argument("--" + f.replace("_", "-"), dest=f, default=None, metavar="FILE",
                       help=what)
    p.add_argument("--loftr-weights", default=None, metavar="WEIGHTS",
                   help="LoFTR weights: .npz, official .ckpt, registry name (e.g. "
                        "loftr-outdoor) or hf://...; default: SIFT")
    p.add_argument("--depth-scale", type=float, default=0.001, metavar="M_PER_UNIT",
                   help="metres per unit of 16-bit depth PNGs (default 0.001 = millimetres)")
    p.add_argument("--out", default="outputs/match", metavar="DIR",
                   help="output folder (default outputs/match)")

    add_demo_args(sub.add_parser("demo", help="pose of a synthetic object pair",
                                 description="The end-to-end demo on a synthetic pair.",
                                 formatter_class=fmt, epilog=DEMO_EPILOG))
    w = sub.add_parser("weights", help="named pretrained checkpoints: list, fetch, convert",
                       formatter_class=fmt, epilog=WEIGHTS_EPILOG)
    add_weights_args(w)
    for act in w._actions:
        if isinstance(act, argparse._SubParsersAction) and act.help is None:
            act.help = "list, fetch or convert"
    for name, sp in _subparsers(w).items():
        sp.formatter_class = fmt
        sp.epilog = sp.epilog or WEIGHTS_EPILOG
        for act in sp._actions:
            if act.help is None and (name, act.dest) in _WEIGHTS_HELP:
                act.help = _WEIGHTS_HELP[(name, act.dest)]
    return ap


def _subparsers(p: argparse.ArgumentParser) -> dict:
    """``{name: parser}`` of ``p``'s subcommands."""
    out = {}
    for act in p._actions:
        if isinstance(act, argparse._SubParsersAction):
            out.update(act.choices)
    return out


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    if args.cmd == "weights":
        from singref6d_jax.weights import run_weights_args
        try:
            return run_weights_args(args)
        except (ValueError, OSError) as e:
            print(f"singref6d weights: error: {e}", file=sys.stderr)
            return 2
    try:
        if args.cmd == "pose":
            return _cmd_pose(args)            # JAX and its cache once the inputs are checked
        _enable_compilation_cache()
        if args.cmd == "depth":
            return _cmd_depth(args)
        if args.cmd == "match":
            return _cmd_match(args)
        from singref6d_jax.demo import run_demo_args
        run_demo_args(args)
        return 0
    except (ValueError, FileNotFoundError) as e:
        print(f"singref6d {args.cmd}: error: {e}", file=sys.stderr)
        return 2
