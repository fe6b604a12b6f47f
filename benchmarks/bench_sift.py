"""SIFT against ASIFT (``SiftConfig.affine_tilt``): matching time and matches per viewpoint gap.

Renders synthetic pairs (box and cylinder, the query turned about the world X axis by each
``--angles`` degree, ``--size`` frames framed like the pipeline's ROI crops) and matches
each pair with plain SIFT and with ASIFT at each ``--tilts`` value, inside the object masks.
Prints the CPU (``lscpu``), then per setting the median matching time per pair and its
ratio to plain SIFT, and per angle the median number of matches and of right ones (the
ground truth puts the query keypoint within 3 px of its match). The two matchers run in
turn on each pair (``--repeats`` times each), so load drift on a shared machine hits both.

    python benchmarks/bench_sift.py [--angles 15 45 75 90 120] [--tilts 3 4 5] [--repeats 3]
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from singref6d_jax.data.synthetic import make_pair  # noqa: E402
from singref6d_jax.matching.sift import SiftConfig, sift_match  # noqa: E402
from testing.problems import match_reprojection_error  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--angles", type=float, nargs="+", default=[15, 45, 75, 90, 120])
    ap.add_argument("--tilts", type=int, nargs="+", default=[3, 4, 5])
    ap.add_argument("--kinds", nargs="+", default=["box", "cylinder"])
    ap.add_argument("--size", type=int, default=256, help="square frame size (the ROI crop's)")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    if any(t < 1 for t in args.tilts):
        raise SystemExit(f"--tilts: got {args.tilts}, expected ASIFT tilts >= 1")

    from testing.machine import report
    print(report())
    import cv2
    print(f"# SIFT vs ASIFT matching, OpenCV {cv2.__version__}, {args.size}x{args.size}, "
          f"repeats {args.repeats}, kinds {args.kinds}, angles {args.angles}")
    settings = [0] + list(args.tilts)
    times = {t: [] for t in settings}
    counts = {(t, a): [] for t in settings for a in args.angles}
    for kind in args.kinds:
        for a in args.angles:
            p = make_pair(kind, axis="x", angle_deg=a, hw=(args.size, args.size),
                          distance=0.3, seed=1)
            for t in settings:
                cfg = SiftConfig(num_slots=2048, affine_tilt=t)
                best = np.inf
                for _ in range(args.repeats):
                    t0 = time.perf_counter()
                    m = sift_match(p.query.rgb, p.ref.rgb, p.query.mask, p.ref.mask, cfg)
                    best = min(best, time.perf_counter() - t0)
                times[t].append(best)
                v = np.asarray(m.valid)
                k0, k1 = np.asarray(m.kpts0)[v], np.asarray(m.kpts1)[v]
                right = int((match_reprojection_error(p, k0, k1) < 3).sum()) if v.any() else 0
                counts[(t, a)].append((int(v.sum()), right))
    base = np.median(times[0])
    print("\n| matcher | median s / pair (best of repeats) | x plain SIFT |")
    print("|---|---|---|")
    for t in settings:
        name = "SIFT" if t == 0 else f"ASIFT tilt {t}"
        print(f"| {name} | {np.median(times[t]):.3f} | {np.median(times[t]) / base:.1f} |")
    print("\n| angle | " + " | ".join("SIFT" if t == 0 else f"ASIFT {t}" for t in settings)
          + " |   (median matches / right matches over the kinds)")
    print("|---|" + "---|" * len(settings))
    for a in args.angles:
        cells = []
        for t in settings:
            c = np.array(counts[(t, a)])
            cells.append(f"{np.median(c[:, 0]):.0f} / {np.median(c[:, 1]):.0f}")
        print(f"| {a:.0f}° | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
