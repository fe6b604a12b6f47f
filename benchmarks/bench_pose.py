"""Pose-solver benchmarks.

RANSAC (default): our jitted RANSAC vs Open3D's correspondence RANSAC. Same 2000
correspondences (50% outliers, 2 mm noise) solved by both in one run; prints medians, the
ratio and both rotation errors.

    python benchmarks/bench_pose.py [--repeats 30] [--hypotheses 1024]

Open3D (extra `bench`) needs Debian's libusb-1.0-0.

PointDSC (``--pointdsc``, issue #30): our Flax PointDSC (``models/pointdsc.py``, jitted
test path: network, NMS seeds, spectral matching, post-refinement) against the official
model restated in torch (``testing/references.py``; the official code is not installable),
with the same weights (the release architecture 12 x 128, seeded and calibrated as in the
parity tests, converted by our converter), per pair (batch 1) at each ``--sizes`` N, the
official in float32 and under bf16 autocast where it runs (ours is float32), and our RANSAC on the same
correspondences; scene-scale problems (2 m, 50 % outliers), the release's units.

    python benchmarks/bench_pose.py --pointdsc [--sizes 256 1024] [--repeats 10]
"""
import argparse
import platform
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

# the repository root: the package and the shared test helpers (``testing/``)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from singref6d_jax.geometry import rotation_error  # noqa: E402
from singref6d_jax.pose import RansacConfig, ransac  # noqa: E402
from testing.problems import rigid_problem  # noqa: E402


def rot_err_deg(Rest, R):
    return float(np.rad2deg(rotation_error(np.asarray(Rest, np.float32), R.astype(np.float32))))


def _timed(fn, repeats):
    fn()                                       # compile / warm up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def bench_pointdsc(sizes, repeats):
    import torch

    from singref6d_jax.checkpoint import unflatten_tree
    from singref6d_jax.convert.pointdsc import convert_state_dict
    from singref6d_jax.models import pointdsc as P
    from testing import references as R
    from testing.machine import report

    print(report())
    print(f"jax {jax.__version__} ({jax.devices()[0].platform}), torch {torch.__version__} "
          f"({torch.get_num_threads()} threads)")
    m = R.calibrated_official_pointdsc(0, num_layers=12, num_channels=128, k=40).float()
    sd = {k: v.numpy() for k, v in m.state_dict().items()}
    flat, cfg = convert_state_dict(sd, {"k": 40})
    cfg = P.PointDSCConfig(**{**cfg.to_dict(), "input_scale": 1.0})
    var = unflatten_tree(flat)
    f = jax.jit(P.apply, static_argnums=1)
    rcfg = RansacConfig(inlier_threshold=0.1)
    g = jax.jit(ransac, static_argnames=("cfg",))
    print("N     ours f32 (ms)  official f32 (ms)  official bf16 (ms)  ratio f32  "
          "ratio bf16  our RANSAC (ms)  rot err ours / official / RANSAC (deg)")
    for n in sizes:
        src, dst, T = R.pointdsc_problem(n, n, 0.5)
        s32, d32 = src[None].astype(np.float32), dst[None].astype(np.float32)
        st, dt = torch.tensor(s32), torch.tensor(d32)
        data = {"corr_pos": R.pointdsc_corr_pos(st, dt), "src_keypts": st, "tgt_keypts": dt,
                "testing": True}

        def ours():
            return jax.block_until_ready(f(var, cfg, s32, d32, None))

        def official(bf16=False):
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                return m(data)

        def ours_ransac():
            return jax.block_until_ready(g(jax.random.PRNGKey(0), s32[0], d32[0], cfg=rcfg))

        t_o, t_r = _timed(ours, repeats), _timed(official, repeats)
        try:
            t_b = _timed(lambda: official(True), repeats)
        except RuntimeError as err:    # the official power iteration's allclose(bf16, f32)
            t_b, why = float("nan"), str(err).splitlines()[0]
            print(f"  official under bf16 autocast fails: RuntimeError: {why}")
        t_rs = _timed(ours_ransac, repeats)
        e = [rot_err_deg(np.asarray(ours()["T"][0][:3, :3]), T[:3, :3]),
             rot_err_deg(official()["final_trans"][0, :3, :3].float().numpy(), T[:3, :3]),
             rot_err_deg(np.asarray(ours_ransac().T[:3, :3]), T[:3, :3])]
        print(f"{n:<5} {t_o * 1e3:13.1f}  {t_r * 1e3:17.1f}  {t_b * 1e3:18.1f}  "
              f"{t_r / t_o:9.2f}  {t_b / t_o:10.2f}  {t_rs * 1e3:15.1f}  "
              + " / ".join(f"{x:.3f}" for x in e))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--pointdsc", action="store_true", help="PointDSC: ours vs official")
    ap.add_argument("--sizes", type=int, nargs="+", default=[256, 1024])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--hypotheses", type=int, default=1024)
    ap.add_argument("--threshold", type=float, default=0.01)
    ap.add_argument("--open3d-iters", type=int, default=100000)
    ap.add_argument("--open3d-confidence", type=float, default=0.999)
    a = ap.parse_args()
    if a.pointdsc:
        return bench_pointdsc(a.sizes, a.repeats)
    import open3d as o3d

    cfg = RansacConfig(num_hypotheses=a.hypotheses, inlier_threshold=a.threshold)
    cfg_raw = RansacConfig(num_hypotheses=a.hypotheses, inlier_threshold=a.threshold,
                           refine_iters=0)
    f = jax.jit(ransac, static_argnames=("cfg",))
    ours, ours_raw, o3, e_ours, e_raw, e_o3 = [], [], [], [], [], []
    for rep in range(a.repeats + 1):
        src, dst, R, t, _ = rigid_problem(rep, outlier_frac=0.5)
        s, d = jnp.asarray(src), jnp.asarray(dst)
        key = jax.random.PRNGKey(rep)
        for c, times, errs in ((cfg, ours, e_ours), (cfg_raw, ours_raw, e_raw)):
            t0 = time.perf_counter()
            res = jax.block_until_ready(f(key, s, d, cfg=c))
            dt = time.perf_counter() - t0
            if rep > 0:                          # rep 0 compiles
                times.append(dt)
                errs.append(rot_err_deg(res.T[:3, :3], R))
        ps, pd = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
        ps.points = o3d.utility.Vector3dVector(src.astype(np.float64))
        pd.points = o3d.utility.Vector3dVector(dst.astype(np.float64))
        corr = o3d.utility.Vector2iVector(np.stack([np.arange(len(src))] * 2, 1).astype(np.int32))
        t0 = time.perf_counter()
        r = o3d.pipelines.registration.registration_ransac_based_on_correspondence(
            ps, pd, corr, a.threshold,
            o3d.pipelines.registration.TransformationEstimationPointToPoint(False), 3, [],
            o3d.pipelines.registration.RANSACConvergenceCriteria(a.open3d_iters,
                                                                 a.open3d_confidence))
        dt = time.perf_counter() - t0
        if rep > 0:
            o3.append(dt)
            e_o3.append(rot_err_deg(np.asarray(r.transformation)[:3, :3], R))
    med = lambda x: float(np.median(x))
    print(f"machine: {platform.processor() or platform.machine()}, jax {jax.__version__} "
          f"({jax.devices()[0].platform}), open3d {o3d.__version__}")
    print(f"problem: 2000 correspondences, 50% outliers, 2 mm noise, {a.repeats} problems")
    print(f"ours ({a.hypotheses} hyp + IRLS): median {med(ours) * 1e3:.2f} ms, "
          f"rot err median {med(e_ours):.3f} deg (max {max(e_ours):.3f})")
    print(f"ours ({a.hypotheses} hyp, no refine): median {med(ours_raw) * 1e3:.2f} ms, "
          f"rot err median {med(e_raw):.3f} deg")
    print(f"open3d ransac_based_on_correspondence: median {med(o3) * 1e3:.2f} ms, "
          f"rot err median {med(e_o3):.3f} deg (max {max(e_o3):.3f})")
    print(f"speed ratio open3d/ours: {med(o3) / med(ours):.2f}x")


if __name__ == "__main__":
    main()
