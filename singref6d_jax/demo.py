"""The end-to-end demo: a synthetic query/reference pair -> depth -> matches -> pose.

Used by ``scripts/demo.py`` and ``python -m singref6d_jax demo``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import numpy as np

from singref6d_jax.correspondence import pose_from_matches
from singref6d_jax.data.synthetic import OBJECT_KINDS, make_pair
from singref6d_jax.geometry import rotation_error, translation_error
from singref6d_jax.matching.sift import SiftConfig, sift_match
from singref6d_jax.pose import RansacConfig

__all__ = ["run_demo", "add_demo_args"]


def add_demo_args(p):
    """Register the demo's command-line options on an ``argparse`` parser."""
    p.add_argument("--out", default="outputs/demo", help="output folder (result.json, demo.png)")
    p.add_argument("--object", default="box", choices=OBJECT_KINDS)
    p.add_argument("--axis", default="z", choices=("x", "y", "z"),
                   help="axis of the query-reference rotation (reference camera frame)")
    p.add_argument("--angle", type=float, default=30.0, help="query-reference rotation, degrees")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"))
    p.add_argument("--hypotheses", type=int, default=1024, help="RANSAC hypotheses")
    p.add_argument("--threshold", type=float, default=0.01, help="RANSAC inlier threshold, m")
    return p


def run_demo(out: str | Path = "outputs/demo", object: str = "box", axis: str = "z",
             angle: float = 30.0, seed: int = 0, size=(480, 640), hypotheses: int = 1024,
             threshold: float = 0.01, verbose: bool = True) -> dict:
    """Run the demo and write ``result.json`` and ``demo.png`` under ``out``.

    Depth: the renderer's exact depth (oracle; the paper's "GT depth" rows). Matching:
    OpenCV SIFT inside the object masks (the paper's SIFT baseline). Returns the result
    dict that is written to ``result.json``.
    """
    from singref6d_jax.viz import pose_figure

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t = {}
    t0 = time.perf_counter()
    pair = make_pair(object, axis=axis, angle_deg=angle, hw=tuple(size), seed=seed)
    t["render_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    depth_q, depth_r = pair.query.depth, pair.ref.depth      # oracle depth
    t["depth_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    m = sift_match(pair.query.rgb, pair.ref.rgb, pair.query.mask, pair.ref.mask, SiftConfig())
    t["match_s"] = time.perf_counter() - t0

    cfg = RansacConfig(num_hypotheses=hypotheses, inlier_threshold=threshold)
    solve = jax.jit(pose_from_matches, static_argnames=("cfg",))
    args = (jax.random.PRNGKey(seed), m, depth_q, depth_r, pair.query.K, pair.ref.K,
            pair.ref.T_m2c)
    t0 = time.perf_counter()
    q = jax.block_until_ready(solve(*args, cfg=cfg))
    t["solve_first_call_s"] = time.perf_counter() - t0       # includes XLA compilation
    t0 = time.perf_counter()
    q = jax.block_until_ready(solve(*args, cfg=cfg))
    t["solve_s"] = time.perf_counter() - t0

    T_est = np.asarray(q.T_query)
    T_gt = pair.query.T_m2c
    rot_err = float(np.rad2deg(rotation_error(T_est, T_gt)))
    tra_err = float(translation_error(T_est, T_gt))
    result = {
        "object": object, "axis": axis, "angle_deg": angle, "seed": seed,
        "depth": "oracle (renderer)", "matcher": "sift",
        "valid": bool(q.solve.valid),
        "rotation_error_deg": rot_err, "translation_error_m": tra_err,
        "num_matches": int(np.sum(m.valid)), "num_inliers": int(q.solve.num_inliers),
        "T_query_est": T_est.tolist(), "T_query_gt": np.asarray(T_gt).tolist(),
        "seconds": {k: round(v, 4) for k, v in t.items()},
        "device": jax.devices()[0].platform,
    }
    (out / "result.json").write_text(json.dumps(result, indent=2))
    pose_figure(out / "demo.png", pair.query.rgb, pair.ref.rgb, np.asarray(m.kpts0),
                np.asarray(m.kpts1), np.asarray(m.valid), np.asarray(q.solve.inliers),
                pair.mesh.bounds, pair.query.K, T_gt, T_est, depth_query=depth_q,
                title=f"{object}, {angle:g} deg about {axis}: rot err {rot_err:.2f} deg, "
                      f"trans err {tra_err * 1000:.1f} mm")
    if verbose:
        print(f"SingRef6D-JAX demo ({object}, query rotated {angle:g} deg about {axis}; "
              f"depth: oracle, matcher: SIFT, device: {result['device']})")
        print(f"  matches {result['num_matches']}, inliers {result['num_inliers']}, "
              f"valid {result['valid']}")
        print(f"  rotation error {rot_err:.3f} deg, translation error {tra_err * 1000:.2f} mm")
        print("  seconds: " + ", ".join(f"{k} {v:.3f}" for k, v in t.items()))
        print(f"  wrote {out / 'result.json'} and {out / 'demo.png'}")
    return result
