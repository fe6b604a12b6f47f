"""The end-to-end demo: a synthetic query/reference pair -> depth -> matches -> pose.

Used by ``scripts/demo.py`` and ``python -m singref6d_jax demo``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import numpy as np

from singref6d_jax.data.synthetic import OBJECT_KINDS, make_pair
from singref6d_jax.geometry import rotation_error, translation_error
from singref6d_jax.pipeline import PipelineConfig, infer
from singref6d_jax.pose import RansacConfig
from singref6d_jax.status import status_name

__all__ = ["run_demo", "add_demo_args", "STATUS_WHY"]

# why a pair failed, in words (the codes of :mod:`singref6d_jax.status`)
STATUS_WHY = {
    "empty_mask": "the query or reference mask has no pixel",
    "crop_outside_image": "the object crop holds no in-image pixel of the mask",
    "no_depth_at_matches": "fewer than 3 matches have valid depth on both sides",
    "too_few_matches": "fewer than 3 valid matches",
    "no_consensus": "no pose hypothesis gathers enough inliers",
    "degenerate_inliers": "the inliers lie on a line or a tiny patch",
    "rejected_by_verification": "the dense check (masks, depth, free space) rejected the pose",
    "mask_too_small": "the query or reference mask is too small to carry a pose",
}


def add_demo_args(p):
    """Register the demo's command-line options on an ``argparse`` parser (the
    registration options are ``singref6d pose``'s: ``--registration {ransac,pointdsc}``,
    ``--pointdsc-weights``)."""
    from singref6d_jax.registration import add_registration_args

    p.add_argument("--out", default="outputs/demo", help="output folder (result.json, demo.png)")
    p.add_argument("--object", default="box", choices=OBJECT_KINDS,
                   help="synthetic object shape (default box)")
    p.add_argument("--axis", default="z", choices=("x", "y", "z"),
                   help="axis of the query-reference rotation (reference camera frame)")
    p.add_argument("--angle", type=float, default=30.0, help="query-reference rotation, degrees")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the texture, the poses and RANSAC (default 0)")
    p.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"),
                   help="image height and width in pixels (default 480 640)")
    p.add_argument("--hypotheses", type=int, default=1024, help="RANSAC hypotheses")
    p.add_argument("--threshold", type=float, default=0.01, help="RANSAC inlier threshold, m")
    p.add_argument("--depth-weights", default=None,
                   help="DAv2 weights (converted .npz, official file or registry name): use the learned depth instead of the oracle")
    p.add_argument("--scaler-ckpt", default=None, help="trained token scalers (scaler.npz)")
    p.add_argument("--loftr-weights", default=None,
                   help="LoFTR weights (converted .npz, official file or registry name): use depth-aware LoFTR instead of SIFT")
    add_registration_args(p)
    return p


def run_demo_args(args) -> dict:
    """:func:`run_demo` from parsed :func:`add_demo_args` options. ``--registration`` /
    ``--pointdsc-weights`` follow ``singref6d pose``'s rule
    (:func:`singref6d_jax.registration.registration_from_args`: the weights imply pointdsc;
    ``ValueError`` for pointdsc without weights or ransac with them), checked before
    anything is rendered or loaded."""
    from singref6d_jax.registration import registration_from_args

    registration_from_args(args)
    return run_demo(args.out, args.object, args.axis, args.angle, args.seed, tuple(args.size),
                    args.hypotheses, args.threshold, depth_weights=args.depth_weights,
                    scaler_ckpt=args.scaler_ckpt, loftr_weights=args.loftr_weights,
                    pointdsc_weights=args.pointdsc_weights)


def run_demo(out: str | Path = "outputs/demo", object: str = "box", axis: str = "z",
             angle: float = 30.0, seed: int = 0, size=(480, 640), hypotheses: int = 1024,
             threshold: float = 0.01, verbose: bool = True, *, depth_weights=None,
             scaler_ckpt=None, loftr_weights=None, pointdsc_weights=None) -> dict:
    """Run the demo through :func:`singref6d_jax.infer`; write ``result.json`` and
    ``demo.png`` under ``out``.

    Without weight files: the renderer's exact depth (oracle; the paper's "GT depth" rows)
    and OpenCV SIFT inside the object masks (the paper's SIFT baseline). With converted
    weights (``depth_weights``, optionally ``scaler_ckpt``; ``loftr_weights``) the learned
    depth and/or depth-aware LoFTR replace them; the matches are registered with RANSAC,
    or with PointDSC given ``pointdsc_weights`` (its refined pose and best seeds join
    RANSAC's hypotheses in the dense verification). Each weights argument takes what
    :func:`singref6d_jax.load_params` takes (a converted ``.npz``, an official file, a
    registry name). The report says which was used. Returns
    the dict written to ``result.json``: ``depth``, ``matcher``, ``registration``
    (``"ransac"`` or ``"pointdsc"``) and ``pointdsc_weights`` (as given; ``None`` for
    RANSAC), ``valid``, ``status`` (a name of
    :data:`~singref6d_jax.status.STATUS_NAMES`), ``confidence`` and, for a valid pose only,
    the rotation / translation errors and ``T_query_est`` (``None`` for a failed pair:
    its placeholder pose is not an estimate, so no error is reported or drawn).
    """
    from singref6d_jax.viz import crop_mask, pose_figure

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t = {}
    t0 = time.perf_counter()
    pair = make_pair(object, axis=axis, angle_deg=angle, hw=tuple(size), seed=seed)
    t["render_s"] = time.perf_counter() - t0

    ransac = RansacConfig(num_hypotheses=hypotheses, inlier_threshold=threshold)
    if depth_weights or loftr_weights or pointdsc_weights:
        from singref6d_jax.params import load_params

        params, config = load_params(depth_weights, scaler_ckpt, loftr_weights,
                                     pointdsc_weights=pointdsc_weights, ransac=ransac)
    else:
        params, config = None, PipelineConfig(depth="oracle", matcher="sift", ransac=ransac)
    t["load_s"] = time.perf_counter() - t0 - t["render_s"]
    depth_used = "learned (DAv2 + token scalers)" if config.depth == "learned" else "oracle (renderer)"
    matcher_used = "depth-aware LoFTR" if config.matcher == "loftr" else "SIFT"
    registration_used = (f"PointDSC (weights {pointdsc_weights})"
                         if config.registration == "pointdsc" else "RANSAC")
    batch = {"query_rgb": pair.query.rgb[None], "ref_rgb": pair.ref.rgb[None],
             "query_mask": pair.query.mask[None], "ref_mask": pair.ref.mask[None],
             "K_query": pair.query.K[None], "K_ref": pair.ref.K[None],
             "T_ref": pair.ref.T_m2c[None], "key": jax.random.PRNGKey(seed)}
    if config.depth == "oracle":
        batch["query_depth"], batch["ref_depth"] = pair.query.depth[None], pair.ref.depth[None]
    t0 = time.perf_counter()
    res = jax.block_until_ready(infer(params, batch, config))
    t["infer_first_call_s"] = time.perf_counter() - t0        # includes XLA compilation
    t0 = time.perf_counter()
    res = jax.block_until_ready(infer(params, batch, config))
    t["infer_s"] = time.perf_counter() - t0
    m = jax.tree_util.tree_map(lambda a: np.asarray(a[0]), res["matches"])

    T_est = np.asarray(res["T_query"][0])
    T_gt = pair.query.T_m2c
    valid = bool(res["valid"][0])
    status = status_name(np.asarray(res["status"])[0])
    confidence = float(np.asarray(res["confidence"])[0])
    # errors only for a real estimate: an invalid pair's T_query is a placeholder (= T_ref)
    rot_err = float(np.rad2deg(rotation_error(T_est, T_gt))) if valid else None
    tra_err = float(translation_error(T_est, T_gt)) if valid else None
    result = {
        "object": object, "axis": axis, "angle_deg": angle, "seed": seed,
        "depth": depth_used, "matcher": matcher_used, "registration": config.registration,
        "pointdsc_weights": None if pointdsc_weights is None else str(pointdsc_weights),
        "valid": valid, "status": status, "confidence": confidence,
        "rotation_error_deg": rot_err, "translation_error_m": tra_err,
        "num_matches": int(np.sum(m.valid)), "num_inliers": int(res["num_inliers"][0]),
        "T_query_est": T_est.tolist() if valid else None,
        "T_query_gt": np.asarray(T_gt).tolist(),
        "seconds": {k: round(v, 4) for k, v in t.items()},
        "device": jax.devices()[0].platform,
    }
    (out / "result.json").write_text(json.dumps(result, indent=2))
    # the depth the pose was solved with: the ROI crop, coloured over the object only
    crop = np.asarray(res["depth_query"][0])
    size = crop.shape[0]
    crop_m = crop_mask(pair.query.mask, np.asarray(res["box_query"][0]), size)
    head = f"{object}, {angle:g} deg about {axis}: "
    title = (head + f"rot err {rot_err:.2f} deg, trans err {tra_err * 1000:.1f} mm" if valid
             else head + f"pose invalid ({status}), no pose estimated")
    pose_figure(out / "demo.png", pair.query.rgb, pair.ref.rgb, m.kpts0, m.kpts1, m.valid,
                np.asarray(res["inliers"][0]), pair.mesh.bounds, pair.query.K, T_gt,
                T_est if valid else None, depth_query=crop, title=title, status=status,
                confidence=confidence, query_mask=pair.query.mask, ref_mask=pair.ref.mask,
                T_ref=pair.ref.T_m2c, K_ref=pair.ref.K, depth_mask=crop_m,
                depth_title=f"query depth, {size}x{size} ROI crop ({depth_used.split()[0]})")
    if verbose:
        print(f"SingRef6D-JAX demo ({object}, query rotated {angle:g} deg about {axis}; "
              f"depth: {depth_used}, matcher: {matcher_used}, registration: "
              f"{registration_used}, device: {result['device']})")
        print(f"  matches {result['num_matches']}, inliers {result['num_inliers']}, "
              f"valid {result['valid']}, status {status}")
        if valid:
            print(f"  confidence {confidence:.3f}; rotation error {rot_err:.3f} deg, "
                  f"translation error {tra_err * 1000:.2f} mm")
        else:
            print(f"  pose estimation FAILED: {status} "
                  f"({STATUS_WHY.get(status, 'see singref6d_jax.status')}); no pose, so no "
                  "error to report")
        print("  seconds: " + ", ".join(f"{k} {v:.3f}" for k, v in t.items()))
        print(f"  wrote {out / 'result.json'} and {out / 'demo.png'}")
    return result
