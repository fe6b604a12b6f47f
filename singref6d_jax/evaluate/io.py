"""Files: the BOP results CSV (:func:`write_bop_csv` / :func:`read_bop_csv`, per-image
times :func:`image_times`), its file name as bop_toolkit parses it (:func:`bop_method_name`,
:func:`bop_csv_filename`, :func:`result_identity`), the per-pair CSV / JSONL
(:func:`write_per_pair`) and JSON documents with non-finite numbers as ``null``
(:func:`write_json`); every file is written whole or not at all (:func:`atomic_open`).

Numbers are written with 9 significant digits (``format(x, ".9g")``); poses are object ->
camera, ``R`` row-major, ``t`` in millimetres in the BOP CSV (metres in the records).
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
from typing import Any, Mapping, Sequence

import numpy as np

__all__ = ["BOP_CSV_HEADER", "image_times", "write_bop_csv", "read_bop_csv",
           "bop_method_name", "bop_csv_filename", "result_identity", "write_per_pair",
           "jsonable", "write_json", "atomic_open", "write_text"]

BOP_CSV_HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")


@contextlib.contextmanager
def atomic_open(path: str, mode: str = "w", **kw):
    """``open(path, mode)`` for writing whose file appears under ``path`` only when the
    block finishes: written as ``path.partial`` next to it, then renamed (``os.replace``,
    atomic on one file system); on an error or a kill the partial file is all there is, so a
    result file that exists is complete."""
    tmp = f"{path}.partial"
    try:
        with open(tmp, mode, **kw) as f:
            yield f
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _fmt(x: float) -> str:
    return format(float(x), ".9g")


def image_times(records: Sequence[Mapping]) -> dict:
    """BOP per-image run time: ``{(scene_id, im_id): seconds}``, the wall time spent on all
    pairs whose query is that image (the sum of their ``time_s``, failed pairs included:
    BOP's ``time`` is the time to produce all estimates of the image)."""
    out: dict = {}
    for r in records:
        k = (r["scene_id"], r["im_id"])
        out[k] = out.get(k, 0.0) + float(r["time_s"])
    return out


def write_bop_csv(path: str, records: Sequence[Mapping]) -> int:
    """Write the **valid** estimates in the BOP results format; returns rows written.

    Header ``scene_id,im_id,obj_id,score,R,t,time``; ``score``: the pipeline's
    ``confidence`` in [0, 1] (BOP keeps the highest-scoring estimate per target); ``R``:
    9 numbers row-major, ``t``: 3 numbers in millimetres, space separated; ``time``: the
    image's :func:`image_times` entry in seconds, the same on every row of one image (as
    bop_toolkit's ``check_consistent_timings`` requires). Lines end with ``\n``.
    """
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    times = image_times(records)
    n = 0
    with atomic_open(path, "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(BOP_CSV_HEADER)
        for r in records:
            if not r["valid"]:
                continue
            T = np.asarray(r["T_est"], np.float64)
            w.writerow([r["scene_id"], r["im_id"], r["obj_id"], _fmt(r["score"]),
                        " ".join(_fmt(v) for v in T[:3, :3].reshape(-1)),
                        " ".join(_fmt(v) for v in T[:3, 3] * 1000.0),
                        _fmt(times[(r["scene_id"], r["im_id"])])])
            n += 1
    return n


_BOP_NAME_OK = set("abcdefghijklmnopqrstuvwxyzABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789")


def bop_method_name(config=None, method: str | None = None) -> str:
    """The ``METHOD`` part of a BOP results file name.

    ``method=None``: ``singref6d-{matcher}-{depth}`` of ``config`` (``None``: oracle depth +
    SIFT; the matcher ``asift`` for SIFT with ``sift.affine_tilt > 0``), with ``-pointdsc`` appended when ``config`` registers with PointDSC. A given ``method`` is sanitised by one rule: every character other than ASCII
    letters, digits and ``-`` becomes ``-`` (bop_toolkit splits the name on ``_`` and the
    extension on ``.``), e.g. ``"my_method v2.1"`` -> ``"my-method-v2-1"``.
    """
    if method is None:
        matcher = "sift" if config is None else config.matcher
        if matcher == "sift" and config is not None and config.sift.affine_tilt:
            matcher = "asift"
        depth = "oracle" if config is None else config.depth
        method = f"singref6d-{matcher}-{depth}"
        if getattr(config, "registration", "ransac") == "pointdsc":
            method += "-pointdsc"
    out = "".join(c if c in _BOP_NAME_OK or c == "-" else "-" for c in str(method))
    if not out.strip("-"):
        raise ValueError(f"method: got {method!r}, expected a name with letters or digits")
    return out


def bop_csv_filename(method: str, dataset: str, split: str,
                     split_type: str | None = None) -> str:
    """``{method}_{dataset}-{split}[-{split_type}].csv``, the BOP results file name that
    bop_toolkit's ``misc.parse_result_filename`` reads back (its split type follows a
    ``-``; the split folder it then opens is ``{split}_{split_type}``).

    Raises ``ValueError`` naming the part when ``method`` has a ``_`` or ``.``, or
    ``dataset``/``split``/``split_type`` anything but letters and digits (``_``, ``-``
    and ``.`` are separators there)."""
    parts = [("method", method, set("-")), ("dataset", dataset, set()),
             ("split", split, set()), ("split_type", split_type, set())]
    for name, v, extra in parts:
        if v is None and name == "split_type":
            continue
        if not isinstance(v, str) or not v or any(c not in _BOP_NAME_OK | extra for c in v):
            allowed = "ASCII letters, digits" + (" and '-'" if extra else "")
            raise ValueError(
                f"{name}: got {v!r}, expected {allowed} only: bop_toolkit parses "
                "METHOD_DATASET-SPLIT[-SPLITTYPE].csv on '_', '-' and '.'")
    return (f"{method}_{dataset}-{split}" + (f"-{split_type}" if split_type else "")
            + ".csv")


def result_identity(pairs, dataset: str) -> tuple[str, str, str | None]:
    """``(dataset, split, split_type)`` of the data evaluated, for the BOP file name: a BOP
    loader's ``dataset_name`` / ``split_name`` / ``split_type`` (its folder names, e.g.
    ``("tless", "test", "primesense")``); otherwise the dataset key
    (:data:`~singref6d_jax.evaluate.pairs.DATASETS`) and ``"test"`` (``real275``,
    ``clearpose``, and ``synthetic`` for the rendered pairs)."""
    loader = getattr(pairs, "loader", None)
    if loader is not None and getattr(loader, "dataset_name", None) is not None:
        return loader.dataset_name, loader.split_name, loader.split_type
    return dataset, "test", None


def read_bop_csv(path: str) -> list[dict]:
    """Read a BOP results CSV: list of ``{scene_id, im_id, obj_id, score, R [3,3],
    t [3] (mm), time}``. Raises ``ValueError`` naming the file, line and field."""
    out = []
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows or tuple(rows[0]) != BOP_CSV_HEADER:
        raise ValueError(f"{path}: header: got {rows[0] if rows else None}, expected "
                         f"{','.join(BOP_CSV_HEADER)}")
    for ln, row in enumerate(rows[1:], 2):
        if len(row) != 7:
            raise ValueError(f"{path}: line {ln}: got {len(row)} fields, expected 7")
        try:
            R = np.array(row[4].split(), np.float64)
            t = np.array(row[5].split(), np.float64)
        except ValueError:
            raise ValueError(f"{path}: line {ln}: R/t are not numbers") from None
        if R.size != 9 or t.size != 3:
            raise ValueError(f"{path}: line {ln}: field R has {R.size} numbers (expected 9), "
                             f"t has {t.size} (expected 3)")
        ids = []
        for v in row[:3]:
            try:
                ids.append(int(v))
            except ValueError:
                ids.append(v)
        out.append({"scene_id": ids[0], "im_id": ids[1], "obj_id": ids[2],
                    "score": float(row[3]), "R": R.reshape(3, 3), "t": t,
                    "time": float(row[6])})
    return out


def jsonable(x):
    """``x`` as plain JSON values: non-finite floats -> ``None``, numpy scalars and arrays ->
    Python numbers and lists, mapping keys -> ``str``, tuples -> lists (recursively)."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, (np.floating,)):
        return jsonable(float(x))
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, Mapping):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    return x


_PAIR_COLUMNS = ("pair", "scene_id", "im_id", "obj_id", "ref_scene_id", "ref_im_id",
                 "ref_gt_id", "geodesic_deg", "bin", "valid", "score", "num_matches",
                 "num_inliers", "time_s", "re_deg", "te_mm", "vsd_mean", "mssd_mm",
                 "mspd_px", "mspd_640_px", "add_mm", "adds_mm", "add_0.1d_mm", "diameter_mm",
                 "status", "confidence", "re_sym_deg", "false_valid")


def write_per_pair(out_dir: str, records: Sequence[Mapping]) -> tuple[str, str]:
    """``per_pair.csv`` (one row per attempted pair, failures included, errors in mm/deg,
    ``inf`` for failures; then ``status``, ``confidence``, ``re_sym_deg`` and
    ``false_valid``) and ``per_pair.jsonl`` (full records; non-finite -> null)."""
    p_csv = os.path.join(out_dir, "per_pair.csv")
    p_js = os.path.join(out_dir, "per_pair.jsonl")
    tags = sorted({k for r in records for k in r if k.startswith("tag_")})
    with atomic_open(p_csv, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(list(_PAIR_COLUMNS) + tags)
        for r in records:
            mm = lambda v: _fmt(v * 1000.0)  # noqa: E731
            w.writerow([r["pair"], r["scene_id"], r["im_id"], r["obj_id"], r["ref_scene_id"],
                        r["ref_im_id"], r["ref_gt_id"], _fmt(math.degrees(r["geodesic_rad"])),
                        r["bin"], int(r["valid"]), _fmt(r["score"]), r["num_matches"],
                        r["num_inliers"], _fmt(r["time_s"]), _fmt(math.degrees(r["re"])),
                        mm(r["te"]), _fmt(float(np.mean(r["vsd"]))), mm(r["mssd"]),
                        _fmt(r["mspd"]), _fmt(r["mspd_640"]), mm(r["add"]), mm(r["adds"]),
                        mm(r["add_0.1d"]), mm(r["diameter"]), r["status"],
                        _fmt(r["confidence"]), _fmt(math.degrees(r["re_sym"])),
                        int(r["false_valid"])] + [r.get(t, "") for t in tags])
    with atomic_open(p_js, "w") as f:
        for r in records:
            f.write(json.dumps(jsonable(r)) + "\n")
    return p_csv, p_js


def write_text(path: str, text: str) -> str:
    """Write ``text`` to ``path`` (:func:`atomic_open`); returns ``path``."""
    with atomic_open(path, "w") as f:
        f.write(text)
    return path


def write_json(path: str, doc: Any) -> str:
    """Write ``doc`` as indented JSON (:func:`jsonable` first: non-finite numbers become
    ``null``, numpy scalars and arrays plain numbers and lists); returns ``path``."""
    with atomic_open(path, "w") as f:
        json.dump(jsonable(doc), f, indent=1)
    return path
