"""``singref6d pose``: the query's 6D pose from query / reference pairs (one, or many with
``--list``), written as JSON, BOP results rows (``--out-csv``) and figures (``--viz``)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from singref6d_jax.cli.common import (_add_weight_args, _enable_compilation_cache, _pipeline,
                                      _registration)
from singref6d_jax.cli.inputs import (CAMERA_HELP, PAIR_FILES, PAIR_IDS, _check_pair_files,
                                      _ids, _pair_batch, _read_list, read_models_info_box)

POSE_EPILOG = CAMERA_HELP + """

Output (--out, JSON; a list for --list): per pair "valid", "status" ("ok" or why it failed,
see singref6d_jax/status.py), "confidence" and "score" (the same, in [0, 1]), "T_query"
(4x4 object -> query camera, metres; for an invalid pair a placeholder equal to T_ref),
"R" (9 numbers row-major) and "t" (mm) in BOP units (null when invalid), "scale_q2r" (the
relative scale of the query depth to the reference depth estimated with the pose when a
depth error is modelled, see --depth-error; 1 otherwise), "num_matches", "num_inliers",
"timings" (seconds: read_s, infer_s; the first pair of an image size
includes XLA compilation), "scene_id"/"im_id"/"obj_id" (defaults 0/0/1), "depth",
"matcher" and "registration" (ransac, or pointdsc with --pointdsc-weights) used.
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
  singref6d pose --query q.png --ref r.png --query-mask qm.png --ref-mask rm.png \\
      --camera cam.json --query-depth qd.png --ref-depth rd.png \\
      --registration pointdsc --pointdsc-weights pointdsc-3dmatch --out pose.json
"""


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


def add_parser(sub) -> argparse.ArgumentParser:
    """The ``pose`` subcommand's parser, added to ``sub``."""
    fmt = argparse.RawDescriptionHelpFormatter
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
    from singref6d_jax.devices import add_device_args

    add_device_args(p, "with --list: run the pairs in batches of N (or all) devices, each pair "
                       "on one of them; the poses are those of a one-device run (default: "
                       "one pair at a time on JAX's default device)")
    _add_weight_args(p)
    p.add_argument("--sift-affine-tilt", type=int, default=None, metavar="T",
                   help="SIFT matching (no --loftr-weights): 0 = plain SIFT (default), T >= 1 "
                        "= ASIFT, SIFT also on views with simulated tilts up to T (4: many "
                        "more matches beyond a 45-degree viewpoint gap, at about 16x the "
                        "matching time)")
    return p


def _viz_path(path, k: int, many: bool) -> Path:
    p = Path(path)
    return p.with_name(f"{p.stem}_{k:03d}{p.suffix or '.png'}") if many else p


def run(args, enable_cache=_enable_compilation_cache, load_pipeline=_pipeline) -> int:
    """``singref6d pose``: every pair's files are checked before JAX and the weights are
    loaded (``enable_cache()``, ``load_pipeline(args)``; :func:`singref6d_jax.cli.main`
    passes its module's, which tests replace), then each pair is posed; writes ``--out``
    (and ``--out-csv``, ``--viz``) and prints a line per pair."""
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
    tilt = args.sift_affine_tilt
    if tilt is not None and (tilt < 0 or args.loftr_weights is not None):
        raise ValueError(f"--sift-affine-tilt: got {tilt}" + (
            " with --loftr-weights, expected it only with SIFT matching" if tilt >= 0 else
            ", expected 0 (plain SIFT) or >= 1 (ASIFT's largest simulated tilt)"))
    _registration(args)                       # --registration pointdsc needs its weights
    if args.models_info:
        read_models_info_box(args.models_info, _ids(items[0])["obj_id"])
    from singref6d_jax.devices import setup_devices

    devices = setup_devices(args)
    enable_cache()
    import jax

    params, config = load_pipeline(args)
    posed = (_posed_one_by_one(items, params, config, args) if devices is None
             else _posed_on_devices(items, params, config, args, devices))
    results = []
    for k, (item, b, out, timings) in enumerate(posed):
        rec = _pose_result(item, out, config, timings)
        results.append(rec)
        if args.viz and jax.process_index() == 0:
            ib = read_models_info_box(args.models_info, rec["obj_id"]) if args.models_info \
                else None
            rec["viz"] = str(_write_viz(_viz_path(args.viz, k, bool(args.list)), b, out, rec, ib,
                                        config))
    if jax.process_index() != 0:
        return 0                              # process 0 writes and reports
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


def _posed_one_by_one(items, params, config, args):
    """``(item, batch, out, timings)`` of each pair, one ``infer`` call each."""
    import jax
    from tqdm import tqdm

    from singref6d_jax.pipeline import infer

    for item in tqdm(items, disable=len(items) < 2, desc="pairs"):
        t0 = time.perf_counter()
        b = _pair_batch(item, args.depth_scale, config.depth == "oracle")
        t1 = time.perf_counter()
        out = jax.block_until_ready(infer(params, b, config))
        t2 = time.perf_counter()
        yield item, b, out, {"read_s": t1 - t0, "infer_s": t2 - t1}


def _posed_on_devices(items, params, config, args, devices):
    """As :func:`_posed_one_by_one`, the pairs in batches sharded over a mesh of ``devices``
    (consecutive pairs of one image size; a short batch padded with its last pair). Each pair
    gets the key a one-pair call gives it, so the poses are those of a one-device run;
    ``infer_s`` is the batch's time over its pairs."""
    import jax
    from tqdm import tqdm

    from singref6d_jax import sharding as shd
    from singref6d_jax.pipeline import infer

    mesh = shd.make_mesh(shd.parse_devices(devices))
    n = mesh.devices.size
    params = None if params is None else shd.replicate(params, mesh)
    one_key = np.asarray(jax.random.split(jax.random.PRNGKey(0), 1))   # a one-pair call's key
    bar = tqdm(total=len(items), disable=len(items) < 2 or jax.process_index() != 0,
               desc="pairs")

    def flush(group):
        real = len(group)
        group = group + [group[-1]] * (n - real)
        batch = {k: np.concatenate([g[1][k] for g in group]) for k in group[0][1]
                 if group[0][1][k] is not None}
        batch["pair_keys"] = np.repeat(one_key, n, axis=0)
        t0 = time.perf_counter()
        out = infer(params, shd.shard_batch(batch, mesh), config)
        out = shd.gather(jax.block_until_ready(out))
        dt = (time.perf_counter() - t0) / real
        bar.update(real)
        for i, (item, b, read_s) in enumerate(group[:real]):
            yield item, b, jax.tree_util.tree_map(lambda a: a[i:i + 1], out), \
                {"read_s": read_s, "infer_s": dt}

    group, shape = [], None
    for item in items:
        t0 = time.perf_counter()
        b = _pair_batch(item, args.depth_scale, config.depth == "oracle")
        read_s = time.perf_counter() - t0
        sh = (b["query_rgb"].shape, b["ref_rgb"].shape,
              tuple(sorted(k for k, v in b.items() if v is not None)))
        if group and (sh != shape or len(group) == n):
            yield from flush(group)
            group = []
        shape = sh
        group.append((item, b, read_s))
    if group:
        yield from flush(group)
    bar.close()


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
    ``T_q2r``, match and inlier counts, ids, timings (seconds), the depth, matcher and
    registration used."""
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
            "depth": config.depth, "matcher": config.matcher,
            "registration": config.registration}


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
