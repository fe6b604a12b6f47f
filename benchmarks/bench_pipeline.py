"""Whole-pipeline throughput: ``singref6d_jax.infer`` vs the composed PyTorch reference.

Same random weights for both (the official Depth-Anything-V2 ViT-S and kornia's LoFTR,
seeded, converted through our converters), the same synthetic pairs and 256x256 crops:

* ours: ``infer`` (full-frame learned depth -> crop -> depth-aware LoFTR -> RANSAC), warm,
  for B = 1 and B = 8, with a per-stage breakdown (each stage jitted on its own);
* reference: the composed PyTorch reference of the same learned path
  (``testing.references.composed_reference``, float32, eager): official DAv2
  metric depth of both FULL frames (official preprocessing, one forward per side), the ROI
  crops (NumPy / torch), SingRef6D's depth-aware fusion on kornia's backbone (image and
  depth passes at both levels), kornia's LoFTR matching stages with the object masks and the
  back-projection -- the computation ``tests/test_pipeline_parity.py`` proves ours equal
  to -- then Open3D's correspondence RANSAC for the pose (the reference has no RANSAC of
  its own);
* pose: match-only RANSAC in both (``verify=None``: the dense verification, beyond the
  paper, has no counterpart in the reference; ``bench_verify.py`` times it);
* coarse threshold 0 in both matchers (with random weights the default 0.2 would leave
  kornia without matches, skipping its fine stage and RANSAC);
* reference cache: 8 queries against ONE reference, with and without
  ``encode_reference`` (the PyTorch reference recomputes the reference for each query).

* precision: ``--precisions f32,bf16`` repeats the B rows with the reference under
  ``torch.autocast("cpu", dtype=torch.bfloat16)`` and ours with ``precision="bfloat16"``
  (the CPU model, its flags and what ``"auto"`` picks are printed first).

* devices: ``--devices 1 2 4`` instead measures data-parallel inference (issue #31): the
  product's default pose stage (oracle depth + SIFT + the verified RANSAC, 256 crops) on a
  batch of ``--per-device`` pairs per device, sharded over 1, 2, 4 devices (forced host
  devices on CPU, one subprocess per count; the real devices on a GPU machine), pairs per
  second and whether every output equals the one-device run of each device's rows. On CPU
  the devices of one process run their rows one after another (they share its cores), so
  this is a correctness and overhead figure there, not a speed-up.

    .venv/bin/python benchmarks/bench_pipeline.py [--repeats 2] [--batch 1 8] [--precisions f32,bf16]
    .venv/bin/python benchmarks/bench_pipeline.py --devices 1 2 4 [--per-device 2]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))


def _pairs(n, hw=(480, 640)):
    from singref6d_jax.data.synthetic import make_pair

    kinds = ("box", "cylinder", "mug")
    return [make_pair(kinds[i % 3], angle_deg=20 + 5 * i, hw=hw, seed=i) for i in range(n)]


def _batch(pairs, same_ref=False):
    import jax

    ref = (lambda p: pairs[0]) if same_ref else (lambda p: p)
    return {"query_rgb": np.stack([p.query.rgb for p in pairs]),
            "ref_rgb": np.stack([ref(p).ref.rgb for p in pairs]),
            "query_mask": np.stack([p.query.mask for p in pairs]),
            "ref_mask": np.stack([ref(p).ref.mask for p in pairs]),
            "K_query": np.stack([p.query.K for p in pairs]),
            "K_ref": np.stack([ref(p).ref.K for p in pairs]),
            "T_ref": np.stack([ref(p).ref.T_m2c for p in pairs]),
            "key": jax.random.PRNGKey(0)}


def _time(fn, repeats):
    import jax

    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), first


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 8])
    ap.add_argument("--skip-reference", action="store_true")
    ap.add_argument("--precisions", default="f32",
                    help="f32 and/or bf16 (bf16: the reference under torch.autocast(bfloat16), "
                         "ours with PipelineConfig(precision='bfloat16'))")
    ap.add_argument("--devices", type=int, nargs="+", default=None,
                    help="measure data-parallel inference on these device counts instead")
    ap.add_argument("--per-device", type=int, default=2, help="pairs per device (--devices)")
    ap.add_argument("--worker", type=int, default=None, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker is not None:
        return _devices_worker(a.worker, a.per_device, a.repeats)
    if a.devices is not None:
        return _devices(a)

    import jax
    import torch

    from bench_depth import build_reference
    from singref6d_jax.convert.depth import convert_state_dict as convert_dav2
    from singref6d_jax.convert.loftr import convert_state_dict as convert_loftr
    from testing.references import kornia_loftr, kornia_loftr_config
    from singref6d_jax.models import depth_anything as dav2
    from singref6d_jax.models import singref_depth as sd
    from singref6d_jax.models.loftr import loftr
    from singref6d_jax import pipeline as pl
    from singref6d_jax.pipeline import PipelineConfig, encode_reference, infer
    from singref6d_jax.pose import RansacConfig

    jax.config.update("jax_default_matmul_precision", "highest")
    torch.set_grad_enabled(False)
    ref_dav2 = build_reference(0, metric=True)
    dparams, dcfg = convert_dav2(ref_dav2.state_dict(), encoder="vits")
    dcfg = dcfg.replace(metric=True, max_depth=20.0)   # the reference is metric x20 too
    mcfg = sd.SingRefDepthConfig(depth=dcfg)
    scaler = sd.init(jax.random.PRNGKey(0), mcfg, depth_params=dparams)["scaler"]
    # coarse threshold 0 in both: random weights give low confidences, and with the default
    # 0.2 kornia would return (almost) no matches and skip the fine stage and RANSAC; this
    # way both run every stage on all mutual-nearest-neighbour matches, as with real weights
    kor = kornia_loftr(kornia_loftr_config(thr=0.0), seed=0)
    lcfg = loftr.LoFTRConfig(num_slots=1024, threshold=0.0)
    lparams = convert_loftr({k: v.numpy() for k, v in kor.state_dict().items()}, lcfg)
    params = {"depth": jax.tree_util.tree_map(jax.numpy.asarray, dparams), "scaler": scaler,
              "matcher": jax.tree_util.tree_map(jax.numpy.asarray, lparams)}
    # match-only RANSAC on both sides (equal work); `benchmarks/bench_verify.py` measures
    # what the dense verification adds per pair
    cfg = PipelineConfig(depth="learned", matcher="loftr", depth_model=mcfg, loftr=lcfg,
                         ransac=RansacConfig(num_hypotheses=1024, inlier_threshold=0.01),
                         verify=None)
    from testing.machine import report
    precs = [p.strip() for p in a.precisions.split(",") if p.strip()]
    if not precs or any(p not in ("f32", "bf16") for p in precs):
        raise SystemExit(f"--precisions: got {a.precisions!r}, expected f32 and/or bf16")
    print(report())
    print(f"jax {jax.__version__} ({jax.devices()[0].platform}), torch {torch.__version__}, "
          f"threads {torch.get_num_threads()}; ViT-S DAv2 + LoFTR (random weights), crops 256")

    rows = []
    cfg32 = cfg
    for B, prec in [(b, p) for p in precs for b in a.batch]:
        cfg = cfg32.replace(precision="bfloat16" if prec == "bf16" else "float32")
        lcfg = cfg.loftr
        pairs = _pairs(B)
        batch = _batch(pairs)
        med, first = _time(lambda: infer(params, batch, cfg)["T_query"], a.repeats)
        n_ours = float(np.asarray(infer(params, batch, cfg)["matches"].valid).sum(-1).mean())
        # per-stage: encode (crop + depth + LoFTR features) for one side, matching, pose
        q_in = (batch["query_rgb"], batch["query_mask"], batch["K_query"], None)
        enc_d = jax.jit(lambda p, *x: pl._encode_side(p, *x, cfg.replace(matcher="sift")))
        t_depth, _ = _time(lambda: enc_d(params, *q_in[:3], None)["depth"], a.repeats)
        enc = pl._encode_jit(params, *q_in, cfg)
        t_feat, _ = _time(lambda: pl._encode_jit(params, *q_in, cfg)["features"], a.repeats)
        mfn = jax.jit(lambda p, e0, e1, m0, m1: loftr.match_encoded(p, lcfg, e0, e1, m0, m1))
        t_match, _ = _time(lambda: mfn(params["matcher"], enc["features"], enc["features"],
                                       enc["mask"], enc["mask"]), a.repeats)
        ours = {"B": B, "precision": prec, "ours_s": med, "ours_pairs_per_s": B / med, "compile_s": first - med,
                "depth_one_side_s": t_depth, "encode_one_side_s": t_feat,
                "match_s": t_match, "matches_per_pair": n_ours}
        if not a.skip_reference:
            ours.update(_reference(ref_dav2, kor, params, batch, cfg, a.repeats, prec == "bf16"))
        rows.append(ours)
        print(ours, flush=True)

    # reference cache: 8 queries against one reference (float32)
    cfg = cfg32
    pairs = _pairs(8)
    batch = _batch(pairs, same_ref=True)
    no_cache, _ = _time(lambda: infer(params, batch, cfg)["T_query"], a.repeats)
    cache = encode_reference(params, {k: batch[k][:1] for k in ("ref_rgb", "ref_mask", "K_ref")}, cfg)
    qb = {k: v for k, v in batch.items() if not k.startswith("ref_") and k != "K_ref"}
    with_cache, _ = _time(lambda: infer(params, qb, cfg, ref_cache=cache)["T_query"], a.repeats)
    print(f"8 queries vs 1 reference: no cache {no_cache:.2f} s ({8 / no_cache:.3f} q/s), "
          f"cache {with_cache:.2f} s ({8 / with_cache:.3f} q/s), speed-up "
          f"{no_cache / with_cache:.2f}x")
    for r in rows:
        line = (f"B={r['B']} {r['precision']}: ours {r['ours_s']:.2f} s ({r['ours_pairs_per_s']:.3f} pairs/s, "
                f"compile {r['compile_s']:.1f} s; depth/side {r['depth_one_side_s']:.2f} s, "
                f"crop+depth+features/side {r['encode_one_side_s']:.2f} s, "
                f"match {r['match_s']:.2f} s; {r['matches_per_pair']:.0f} matches/pair)")
        if "ref_s" in r:
            line += (f"; reference {r['ref_s']:.2f} s ({r['B'] / r['ref_s']:.3f} pairs/s; "
                     f"depth {r['ref_depth_s']:.2f}, crop {r['ref_crop_s']:.2f}, "
                     f"depth-aware loftr {r['ref_loftr_s']:.2f}, "
                     f"ransac {r['ref_ransac_s']:.3f}; {r['ref_matches_per_pair']:.0f} matches/pair); "
                     f"ratio ref/ours "
                     f"{r['ref_s'] / r['ours_s']:.2f}x, ref/ours-with-cache "
                     f"{r['ref_s'] / (with_cache * r['B'] / 8):.2f}x")
        print(line)
    return 0


def _devices(a) -> int:
    """``--devices``: one subprocess per device count (the CPU device count is fixed when a
    process starts; on an accelerator machine the real devices are used)."""
    import json
    import os
    import subprocess

    from testing.machine import report

    print(report())
    rows = []
    for n in a.devices:
        env = dict(os.environ)
        import jax

        if jax.default_backend() == "cpu":
            env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                                f" --xla_force_host_platform_device_count={n}").strip()
        p = subprocess.run([sys.executable, __file__, "--worker", str(n), "--per-device",
                            str(a.per_device), "--repeats", str(a.repeats)],
                           env=env, capture_output=True, text=True)
        if p.returncode:
            raise SystemExit(f"--devices {n}: the worker failed:\n{p.stderr[-3000:]}")
        row = json.loads([l for l in p.stdout.splitlines() if l.startswith("{")][-1])
        rows.append(row)
        print(row, flush=True)
    base = rows[0]["pairs_per_s"]
    for r in rows:
        print(f"{r['devices']} {r['platform']} device(s), {r['pairs']} pairs per call: "
              f"{r['median_s']:.2f} s ({r['pairs_per_s']:.3f} pairs/s, "
              f"{r['pairs_per_s'] / base:.2f}x the first row; compile {r['compile_s']:.1f} s); "
              f"outputs equal to the one-device run of each device's rows: {r['equal']}")
    return 0


def _devices_worker(n: int, per_device: int, repeats: int) -> int:
    """One device count: the sharded call vs the one-device calls on each device's rows."""
    import json

    import jax

    from singref6d_jax import sharding as shd
    from singref6d_jax.pipeline import PipelineConfig, infer

    if jax.device_count() < n:
        raise SystemExit(f"--devices {n}: this machine has {jax.device_count()} devices")
    cfg = PipelineConfig(depth="oracle", matcher="sift")
    pairs = _pairs(n * per_device, hw=(240, 320))
    batch = _batch(pairs)
    batch.update(query_depth=np.stack([p.query.depth for p in pairs]),
                 ref_depth=np.stack([p.ref.depth for p in pairs]))
    mesh = shd.make_mesh(n)
    sharded = shd.shard_batch(batch, mesh)
    med, first = _time(lambda: infer(None, sharded, cfg)["T_query"], repeats)
    got = shd.gather(infer(None, sharded, cfg))
    keys = jax.random.split(batch["key"], n * per_device)
    equal = True
    for d in range(n):
        rows = slice(d * per_device, (d + 1) * per_device)
        one = jax.device_get(infer(None, {**{k: v[rows] for k, v in batch.items() if k != "key"},
                                          "pair_keys": keys[rows]}, cfg))
        equal &= all(np.array_equal(x, y[rows]) for x, y in
                     zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(got)))
    print(json.dumps({"devices": n, "platform": jax.devices()[0].platform,
                      "pairs": n * per_device, "median_s": med, "compile_s": first - med,
                      "pairs_per_s": n * per_device / med, "equal": bool(equal)}))
    return 0


def _reference(ref_dav2, kor, params, batch, cfg, repeats, bf16=False):
    """The composed PyTorch reference (:func:`composed_reference`, float32, or under
    ``torch.autocast(bfloat16)`` with ``bf16``) on the same batch, plus Open3D
    correspondence RANSAC (float64) on its 3-D correspondences."""
    import torch
    import open3d as o3d

    from testing.references import composed_reference

    lc = cfg.loftr
    reg = o3d.pipelines.registration

    def run():
        t = {}
        t0 = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            res = composed_reference(ref_dav2, kor, batch, crop_size=cfg.crop_size,
                                     crop_margin=cfg.crop_margin,
                                     input_size=cfg.depth_model.depth.input_size,
                                     depth_weight=lc.depth_weight,
                                     depth_percentile=lc.depth_percentile, timings=t)
        t1 = time.perf_counter()
        for r in res:
            ok = r["point_valid"]
            if ok.sum() < 3:
                continue
            ps, pd = o3d.geometry.PointCloud(), o3d.geometry.PointCloud()
            ps.points = o3d.utility.Vector3dVector(r["points_query"][ok])
            pd.points = o3d.utility.Vector3dVector(r["points_ref"][ok])
            idx = np.arange(int(ok.sum()), dtype=np.int32)
            reg.registration_ransac_based_on_correspondence(
                ps, pd, o3d.utility.Vector2iVector(np.stack([idx, idx], 1)),
                cfg.ransac.inlier_threshold, reg.TransformationEstimationPointToPoint(False), 3,
                [], reg.RANSACConvergenceCriteria(100000, 0.999))
        t2 = time.perf_counter()
        n = float(np.mean([len(r["i_ids"]) for r in res]))
        return (t2 - t0, t["depth"], t["crop"], t["features"] + t["match"] + t["backproject"],
                t2 - t1, n)

    run()
    ts = [run() for _ in range(repeats)]
    med = lambda i: statistics.median(t[i] for t in ts)
    return {"ref_s": med(0), "ref_depth_s": med(1), "ref_crop_s": med(2), "ref_loftr_s": med(3),
            "ref_ransac_s": med(4), "ref_matches_per_pair": med(5)}


if __name__ == "__main__":
    sys.exit(main())
