"""Whole-pipeline parity: ``infer`` (learned depth + depth-aware LoFTR) against the composed
PyTorch reference of :func:`testing.references.composed_reference`.

The reference is written from the reference implementations only (the official
Depth-Anything-V2 code on the full frames with its own preprocessing, the crops in NumPy /
torch, kornia's LoFTR modules with the depth fusion written in torch on top of them,
back-projection in NumPy) and runs in float64; ours runs in float32 with the highest matmul
precision. Both use the same seeded random weights (official DAv2 reduced to D=64 / 4
blocks, metric head x 2 m; kornia LoFTR reduced to widths 32/48/64 with random BatchNorm
statistics and LayerNorm affines), converted by our converters. Our LoFTR runs direct
convolutions (its two encoding programs compile in under half the time the Winograd default
takes; that one's parity with kornia is checked in ``tests/test_loftr.py``).

Data: two real photographs (skimage ``chelsea`` and ``astronaut``), each seen in two framings
of different full-frame sizes (query 120x160, reference 136x176; the box of the reference
framing differs in position and scale), with an elliptic object mask around the same region
of the scene; the query mask touches the top border of the frame, so the crop reaches out
of the image there (zero padding). Batch 2, 128x128 crops, coarse threshold 0 so that every
mutual nearest neighbour is a match (random weights give low confidences).

Asserted: crop depth (full-frame depth, then cropped), crop boxes and intrinsics; identical
coarse match sets; fine keypoints within 2e-3 px of float64 kornia; 3-D correspondences
within 1e-4 relative; and our RANSAC fed the reference's correspondences returning
``infer``'s ``T_q2r`` to 1e-5.
"""

from __future__ import annotations

import copy
import time

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from singref6d_jax.convert.depth import convert_state_dict as convert_dav2
from singref6d_jax.convert.loftr import convert_state_dict as convert_loftr
from testing.configs import TINY_SCALER
from testing.references import (composed_reference, kornia_loftr,
                                              kornia_loftr_config, official_dav2)
from singref6d_jax.models import singref_depth as sd
from singref6d_jax.models.loftr import loftr
from singref6d_jax.pipeline import PipelineConfig, infer
from singref6d_jax.pose import RansacConfig, ransac

jax.config.update("jax_default_matmul_precision", "highest")


QUERY_HW, REF_HW = (120, 160), (136, 176)
CROP = 128
INPUT_SIZE = 98          # DAv2 shorter side: 120x160 -> 98x126, 136x176 -> 98x126
MAX_DEPTH = 2.0
STRIDE = 8


def _view(img, box, hw, ellipse):
    """One framing of a photograph: source box ``(x0, y0, x1, y1)`` resized to ``hw``, the
    object mask = the source ellipse ``(cx, cy, ax, ay)`` mapped into the frame, and a
    pinhole K (principal point off-centre, fx != fy)."""
    x0, y0, x1, y1 = box
    rgb = cv2.resize(np.ascontiguousarray(img[y0:y1, x0:x1]), (hw[1], hw[0]),
                     interpolation=cv2.INTER_AREA)
    yy, xx = np.mgrid[:hw[0], :hw[1]]
    u = (xx + 0.5) * (x1 - x0) / hw[1] + x0 - 0.5
    v = (yy + 0.5) * (y1 - y0) / hw[0] + y0 - 0.5
    cx, cy, ax, ay = ellipse
    mask = ((u - cx) / ax) ** 2 + ((v - cy) / ay) ** 2 < 1
    f = 1.1 * hw[1]
    K = np.array([[f, 0, hw[1] / 2 - 0.3], [0, 1.01 * f, hw[0] / 2 + 0.2], [0, 0, 1]], np.float32)
    return rgb, mask, K


def _batch():
    import skimage.data

    cat, astro = skimage.data.chelsea(), skimage.data.astronaut()
    pairs = [  # (photo, query box, reference box, object ellipse in photo pixels)
        (cat, (20, 10, 420, 310), (60, 0, 451, 300), (260, 120, 110, 95)),
        (astro, (60, 0, 460, 300), (100, 20, 480, 345), (250, 130, 90, 110)),
    ]
    views = [(_view(img, qb, QUERY_HW, e), _view(img, rb, REF_HW, e)) for img, qb, rb, e in pairs]
    T_ref = np.tile(np.eye(4, dtype=np.float32), (len(pairs), 1, 1))
    T_ref[:, 2, 3] = 1.0
    T_ref[1, :3, :3] = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
    return {"query_rgb": np.stack([q[0] for q, _ in views]),
            "query_mask": np.stack([q[1] for q, _ in views]),
            "K_query": np.stack([q[2] for q, _ in views]),
            "ref_rgb": np.stack([r[0] for _, r in views]),
            "ref_mask": np.stack([r[1] for _, r in views]),
            "K_ref": np.stack([r[2] for _, r in views]),
            "T_ref": T_ref, "key": jax.random.PRNGKey(3)}


@pytest.fixture(scope="module")
def run():
    """Models, converted params, ``infer`` and the float64 composed reference (once)."""
    t0 = time.perf_counter()
    dav2_ref = official_dav2(small=True, metric=True, seed=5, max_depth=MAX_DEPTH)
    loftr_ref = kornia_loftr(kornia_loftr_config(small=True, thr=0.0), seed=7)
    dparams, dcfg = convert_dav2(dav2_ref.state_dict(), num_heads=2, layer_idx=[0, 1, 2, 3],
                                 metric=True, max_depth=MAX_DEPTH)
    # narrow scalers (testing.configs): at init they are the identity whatever their width
    mcfg = sd.SingRefDepthConfig(depth=dcfg.replace(input_size=INPUT_SIZE), scaler=TINY_SCALER)
    depth_params = sd.init(jax.random.PRNGKey(0), mcfg, depth_params=dparams)  # scalers at init
    lcfg = loftr.LoFTRConfig(initial_dim=32, block_dims=(32, 48, 64), threshold=0.0,
                             num_slots=256, depth_fusion="add", winograd=False)
    lparams = convert_loftr({k: v.numpy() for k, v in loftr_ref.state_dict().items()}, lcfg)
    params = {**depth_params, "matcher": lparams}
    # the paper's pose stage (match-only RANSAC on the back-projected matches): the depth-error
    # model of the learned path's default (depth_error 0.03, beyond the paper) is off here
    cfg = PipelineConfig(depth="learned", matcher="loftr", depth_model=mcfg, loftr=lcfg,
                         crop_size=CROP, ransac=RansacConfig(inlier_threshold=0.2), verify=None,
                         depth_error=0.0)
    batch = _batch()
    out = jax.device_get(infer(params, batch, cfg))
    t1 = time.perf_counter()
    ref = composed_reference(copy.deepcopy(dav2_ref).double(), copy.deepcopy(loftr_ref).double(),
                             batch, crop_size=CROP, crop_margin=cfg.crop_margin,
                             input_size=INPUT_SIZE, depth_weight=lcfg.depth_weight,
                             depth_percentile=lcfg.depth_percentile)
    t2 = time.perf_counter()
    print(f"setup + infer (compile) {t1 - t0:.1f} s, float64 reference {t2 - t1:.1f} s")
    return {"out": out, "ref": ref, "cfg": cfg, "batch": batch}


def _rel(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / np.abs(b).max())


def _our_slots(out, b):
    """Our valid match slots of pair ``b``: (coarse cell ids of image 0, slot indices)."""
    m = out["matches_crop"]
    v = np.asarray(m.valid[b])
    k0 = np.asarray(m.kpts0[b])
    w = CROP // STRIDE
    cells = (k0[:, 1] // STRIDE * w + k0[:, 0] // STRIDE).astype(np.int64)
    assert np.all(k0[v] % STRIDE == 0), "query keypoints sit on coarse cells"
    n = int(v.sum())
    assert v[:n].all() and not v[n:].any(), "valid slots first"
    return cells[:n], np.arange(n)


def test_crop_depth_boxes_and_intrinsics(run):
    """Full-frame depth then crop: ours vs official DAv2 (float64) + NumPy crops."""
    out, ref = run["out"], run["ref"]
    errs = {}
    for b, r in enumerate(ref):
        assert r["crop_valid"]
        # no nearest-pixel sampling coordinate of the crops sits near a rounding tie
        assert r["tie_distance"] > 1e-3, r["tie_distance"]
        for side in ("query", "ref"):
            errs[f"depth_{side}{b}"] = _rel(out[f"depth_{side}"][b], r[f"depth_{side}"])
            errs[f"box_{side}{b}"] = float(np.abs(out[f"box_{side}"][b] - r[f"box_{side}"]).max())
            errs[f"K_{side}{b}"] = _rel(out[f"K_{side}_crop"][b], r[f"K_{side}"])
            assert (r[f"depth_{side}"] > 0).mean() > 0.5
    print({k: f"{v:.2e}" for k, v in errs.items()})
    assert max(v for k, v in errs.items() if k.startswith("depth")) <= 1e-5
    assert max(v for k, v in errs.items() if k.startswith("box")) <= 1e-4      # pixels
    assert max(v for k, v in errs.items() if k.startswith("K")) <= 1e-6
    # the query crop of pair 0 reaches out of the frame (zero padding path exercised)
    assert ref[0]["box_query"][1] < -0.5


def _cell_pixel(ids):
    """Pixel ``(u, v)`` of coarse cells ``ids`` of the crop: ``8 * (col, row)``."""
    w = CROP // STRIDE
    return np.stack([ids % w, ids // w], -1).astype(np.float64) * STRIDE


def test_matches_coarse_sets_and_fine_keypoints(run):
    """Identical coarse match sets; fine keypoints vs float64 kornia. Ours reports no coarse
    ``j``: it is pinned by the fine keypoint, which lies in the +-4 px window of cell ``j``
    (and within 2e-3 px of the reference's)."""
    out, ref = run["out"], run["ref"]
    m = out["matches_crop"]
    kerr, serr, counts = 0.0, 0.0, []
    for b, r in enumerate(ref):
        cells, slots = _our_slots(out, b)
        counts.append(len(cells))
        assert len(r["i_ids"]) >= 10, f"pair {b}: the test needs matches, got {len(r['i_ids'])}"
        assert len(set(cells.tolist())) == len(cells)
        assert set(cells.tolist()) == set(r["i_ids"].tolist()), f"pair {b}: coarse match sets differ"
        slot_of = dict(zip(cells.tolist(), slots.tolist()))
        s = np.array([slot_of[int(i)] for i in r["i_ids"]])
        k0, k1 = np.asarray(m.kpts0[b])[s], np.asarray(m.kpts1[b])[s]
        np.testing.assert_array_equal(k0, r["kpts0"])
        np.testing.assert_array_equal(r["kpts0"], _cell_pixel(r["i_ids"]))
        # j: our fine keypoint lies in the window of the reference's cell j
        assert np.abs(k1 - _cell_pixel(r["j_ids"])).max() <= 4.0 + 1e-6, f"pair {b}: j differs"
        kerr = max(kerr, float(np.abs(k1 - r["kpts1"]).max()))
        serr = max(serr, float(np.abs(np.asarray(m.score[b])[s] - r["score"]).max()
                               / np.max(r["score"])))
    print(f"matches per pair {counts}; fine keypoints max|d| {kerr:.2e} px vs float64 kornia; "
          f"coarse scores max|d|/max {serr:.2e}")
    assert kerr <= 2e-3
    assert serr <= 1e-4


def _reference_slots(r, n_slots):
    """The reference's correspondences in the pipeline's padded slot layout: valid slots
    first by decreasing (float64) score, ties by cell index; RANSAC weights as
    ``pose_from_matches`` (``max(score, 1e-3)`` on valid slots)."""
    order = np.lexsort((r["i_ids"], -r["score"]))
    n = len(order)
    pad = lambda a, shape: np.concatenate([a[order], np.zeros((n_slots - n,) + shape, a.dtype)])
    ok = pad(r["point_valid"], ())
    w = np.where(ok, np.maximum(pad(r["score"], ()), 1e-3), 0.0)
    return (r["i_ids"][order], pad(r["points_query"], (3,)), pad(r["points_ref"], (3,)), ok, w)


def test_correspondences_3d_and_ransac_pose(run):
    """3-D correspondences vs the reference's back-projection; then our RANSAC, with the
    pipeline's config and per-pair keys (``pipeline._solve``: ``split(key, B)``, vmapped),
    fed the reference's correspondences in the pipeline's slot layout, vs ``infer``."""
    out, ref, cfg = run["out"], run["ref"], run["cfg"]
    pq, pr, ok = (np.asarray(out[k]) for k in ("points_query", "points_ref", "point_valid"))
    N = pq.shape[1]
    perr, slots_ref = 0.0, []
    for b, r in enumerate(ref):
        cells, slots = _our_slots(out, b)
        ids, rq, rr, rok, w = _reference_slots(r, N)
        slots_ref.append((rq, rr, rok, w))
        # the same slot order (by score): RANSAC sees the same sequence of correspondences
        np.testing.assert_array_equal(cells, ids)
        np.testing.assert_array_equal(ok[b], rok)
        assert rok.sum() == len(ids), "every match has depth on both sides"
        # the nearest-pixel depth lookups agree: our fine keypoints round to the same pixels
        k1 = np.asarray(out["matches_crop"].kpts1[b])[slots]
        rk1 = r["kpts1"][np.lexsort((r["i_ids"], -r["score"]))]
        np.testing.assert_array_equal(np.round(k1), np.round(rk1))
        for ours, theirs in ((pq[b], rq), (pr[b], rr)):
            d = np.linalg.norm(ours[rok] - theirs[rok], axis=-1) / np.linalg.norm(theirs[rok], axis=-1)
            perr = max(perr, float(d.max()))
    stack = lambda i, dt: jnp.asarray(np.stack([x[i] for x in slots_ref]).astype(dt))
    keys = jax.random.split(run["batch"]["key"], len(ref))
    solve = jax.jit(jax.vmap(lambda k, s, d, v, w: ransac(k, s, d, v, w, cfg.ransac)))
    res = jax.device_get(solve(keys, stack(0, np.float32), stack(1, np.float32), stack(2, bool),
                               stack(3, np.float32)))
    np.testing.assert_array_equal(res.valid, out["valid"])
    assert res.valid.all(), "the test needs solved poses"
    assert all(not np.allclose(T, np.eye(4), atol=1e-3) for T in res.T)
    np.testing.assert_array_equal(res.inliers, out["inliers"])
    terr = float(np.abs(res.T - out["T_q2r"]).max())
    # and the composition T_query = inv(T_q2r) @ T_ref
    T_query = np.linalg.inv(res.T.astype(np.float64)) @ run["batch"]["T_ref"]
    np.testing.assert_allclose(out["T_query"], T_query, atol=2e-5)
    print(f"inliers {res.num_inliers.tolist()} of {[int(x[2].sum()) for x in slots_ref]}; "
          f"3-D correspondences max |d|/|p| {perr:.2e}; T_q2r max|d| {terr:.2e}")
    assert perr <= 1e-4
    assert terr <= 1e-5
