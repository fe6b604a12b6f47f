"""Per-pair cost of the verified pose stage: match-only RANSAC, + dense verification,
+ geometric hypotheses, + the local search around the best candidates, + the pattern search
on the dense score (the default), and both ends with the depth error modelled
(``depth_error=0.03``, the learned depth's default: depth-aware thresholds and the bounded
similarity refinement of issue #29), side by side with
Open3D's correspondence RANSAC + point-to-point ICP (the closest reference: hypotheses from
matches, refined on the dense clouds).

Inputs are real pipeline inputs: synthetic viewpoint-gap pairs (oracle depth) cropped to
256x256 and matched with SIFT by ``infer`` itself; every variant solves the same padded
correspondences of the same crops. Prints the CPU model and flags, medians (ms per pair)
and the ratios.

    python benchmarks/bench_verify.py [--pairs 8] [--repeats 5]

Open3D (extra ``bench``) needs Debian's libusb-1.0-0.
"""
import argparse
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from singref6d_jax.correspondence import pose_from_matches
from singref6d_jax.data.synthetic import make_pair
from singref6d_jax.pipeline import PipelineConfig, infer
from singref6d_jax.verify import VerifyConfig

# the repository root: the shared benchmark helpers (``testing/``)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from testing.machine import report  # noqa: E402


def _median(fn, repeats):
    fn()                                                           # compile / warm up
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.median(ts))


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--pairs", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--angle", type=float, default=75.0)
    a = ap.parse_args(argv)
    print(report())
    print(f"jax {jax.__version__} backend {jax.default_backend()}")
    ps = [make_pair(("box", "cylinder", "mug")[i % 3], axis="xz"[i % 2], angle_deg=a.angle,
                    hw=(480, 640), seed=i) for i in range(a.pairs)]
    b = {"query_rgb": np.stack([p.query.rgb for p in ps]), "ref_rgb": np.stack([p.ref.rgb for p in ps]),
         "query_mask": np.stack([p.query.mask for p in ps]), "ref_mask": np.stack([p.ref.mask for p in ps]),
         "K_query": np.stack([p.query.K for p in ps]), "K_ref": np.stack([p.ref.K for p in ps]),
         "T_ref": np.stack([p.ref.T_m2c for p in ps]),
         "query_depth": np.stack([p.query.depth for p in ps]),
         "ref_depth": np.stack([p.ref.depth for p in ps])}
    base = PipelineConfig(depth="oracle", matcher="sift", verify=None)
    out = infer(None, b, base)
    m = out["matches_crop"]
    dq, dr, Kq, Kr = out["depth_query"], out["depth_ref"], out["K_query_crop"], out["K_ref_crop"]
    # the crops' masks and gray images, as the pipeline hands them to the pose stage
    from singref6d_jax.pipeline import _encode_jit, _gray
    q = _encode_jit(None, b["query_rgb"], b["query_mask"], b["K_query"], b["query_depth"], base)
    r = _encode_jit(None, b["ref_rgb"], b["ref_mask"], b["K_ref"], b["ref_depth"], base)
    gq, gr = _gray(q["rgb"]), _gray(r["rgb"])
    keys = jax.random.split(jax.random.PRNGKey(0), a.pairs)
    print(f"{a.pairs} pairs at {a.angle:.0f} deg, 256x256 crops, "
          f"{int(np.asarray(m.valid).sum())} SIFT matches in all, {m.valid.shape[1]} slots")

    def variant(vcfg, depth_error=0.0):
        f = jax.jit(jax.vmap(lambda k, mm, a1, a2, k1, k2, T, m1, m2, g1, g2: pose_from_matches(
            k, mm, a1, a2, k1, k2, T, base.ransac, mask_q=m1, mask_r=m2, gray_q=g1, gray_r=g2,
            verify=vcfg, depth_error=depth_error).T_query))
        args = (keys, m, dq, dr, Kq, Kr, jnp.asarray(b["T_ref"]), q["mask"], r["mask"], gq, gr)
        return lambda: jax.block_until_ready(f(*args))

    rows = {"match-only RANSAC": variant(None),
            "+ dense verification": variant(VerifyConfig(geometric=0, perturb_top=0,
                                                         climb_rounds=0)),
            "+ geometric hypotheses": variant(VerifyConfig(perturb_top=0, climb_rounds=0)),
            "+ local search": variant(VerifyConfig(climb_rounds=0)),
            "+ pattern search (the default)": variant(VerifyConfig()),
            "match-only RANSAC, depth_error 0.03": variant(None, 0.03),
            "default, depth_error 0.03 (predicted depth)": variant(VerifyConfig(), 0.03)}
    res = {k: _median(fn, a.repeats) / a.pairs * 1e3 for k, fn in rows.items()}

    try:
        import open3d as o3d
    except ImportError:
        o3d = None
    if o3d is not None:
        from singref6d_jax.correspondence import matches_to_points
        pts = jax.vmap(matches_to_points)(m, dq, dr, Kq, Kr)
        pq, pr, ok = (np.asarray(x) for x in pts)
        clouds = []
        for i in range(a.pairs):
            def cloud(d, mask, K):
                v, u = np.nonzero(np.asarray(mask) & (np.asarray(d) > 0))
                z = np.asarray(d)[v, u]
                K = np.asarray(K)
                xyz = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], -1)
                pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz.astype(np.float64)))
                return pc.random_down_sample(min(1.0, 256 / max(len(xyz), 1)))
            clouds.append((cloud(dq[i], q["mask"][i], Kq[i]), cloud(dr[i], r["mask"][i], Kr[i])))
        reg = o3d.pipelines.registration

        def run_o3d():
            for i in range(a.pairs):
                sel = ok[i]
                n = int(sel.sum())
                s = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pq[i][sel].astype(np.float64)))
                d = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pr[i][sel].astype(np.float64)))
                corr = o3d.utility.Vector2iVector(np.stack([np.arange(n)] * 2, -1))
                T = np.eye(4)
                if n >= 3:
                    T = reg.registration_ransac_based_on_correspondence(
                        s, d, corr, base.ransac.inlier_threshold,
                        reg.TransformationEstimationPointToPoint(False), 3, [],
                        reg.RANSACConvergenceCriteria(base.ransac.num_hypotheses, 0.999)
                    ).transformation
                reg.registration_icp(clouds[i][0], clouds[i][1], 0.01, T,
                                     reg.TransformationEstimationPointToPoint(),
                                     reg.ICPConvergenceCriteria(max_iteration=10))

        res["Open3D RANSAC + ICP (reference)"] = _median(run_o3d, a.repeats) / a.pairs * 1e3
    base_ms = res["match-only RANSAC"]
    print("| variant | ms / pair (median) | / match-only |")
    print("|---|---|---|")
    for k, v in res.items():
        print(f"| {k} | {v:.1f} | {v / base_ms:.2f} |")
    if "Open3D RANSAC + ICP (reference)" in res:
        o = res["Open3D RANSAC + ICP (reference)"]
        print(f"ours (default, verified) / Open3D: {res['+ pattern search (the default)'] / o:.1f}x the time")


if __name__ == "__main__":
    main()
