"""Evaluation (singref6d_jax.evaluate): synthetic pairs end to end through infer (oracle depth
+ SIFT), the BOP results CSV, summaries, viewpoint bins, the viewpoint-gap preset, failure
counting, a run on a small BOP tree written here in the real on-disk format, and the
package's contracts (figures without pyplot, datasets through the registry, load_params'
return shape)."""

import csv
import json
import math
import os
import re

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from singref6d_jax import evaluate as ev
from singref6d_jax import pipeline
from singref6d_jax.data import synthetic as synth
from singref6d_jax.data.base import DatasetError, MissingFileError
from singref6d_jax.data.pairs import load_pairs
from singref6d_jax.evaluate.pairs import _unit_axis
from singref6d_jax.metrics.pose import EvalModel, rotation_error_rad
from singref6d_jax.pipeline import PipelineConfig, infer
from singref6d_jax.status import NO_CONSENSUS, OK, STATUS_NAMES
from testing.configs import FAST_VERIFY
from testing.reuse import reusing
from testing.writers import write_bop_tree

HW = (160, 208)
BATCH = 3
# the evaluation's bookkeeping does not depend on how the pose stage found its poses: the
# dense check without the geometric hypotheses and the local search (testing.configs);
# test_command_line runs the command's own default configuration
CFG = PipelineConfig(depth="oracle", matcher="sift", verify=FAST_VERIFY)
PNG = b"\x89PNG\r\n\x1a\n"
# run's weights record of a setting without weight files (the command line's, for CFG)
NO_WEIGHTS = {"depth": None, "scaler": None, "loftr": None, "pointdsc": None}


def _csv_rows(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


def _spec(i, kind, angle, axis="z"):
    return ev.SyntheticPairSpec(index=i, kind=kind, axis=_unit_axis(axis), angle_deg=angle,
                                azimuth_deg=40.0, elevation_deg=35.0, texture="astronaut",
                                query_background="grass", ref_background="brick", seed=i)


@pytest.fixture(scope="module")
def pipeline_infer():
    """``infer``, each distinct input run once for this module (``testing.reuse``): the
    evaluation runs the first batch of each image shape twice (an untimed warm-up, then the
    timed call)."""
    return reusing(infer)


def _cam_centre(T):
    T = np.asarray(T, np.float64)
    return -T[:3, :3].T @ T[:3, 3]


# ---------------------------------------------------------------- synthetic end to end
def test_synthetic_end_to_end_csv_summary_bins_and_failures(tmp_path, pipeline_infer):
    # one pair per viewpoint bin (angles chosen by hand), pair 2 forced to fail
    specs = [_spec(0, "box", 10.0), _spec(1, "mug", 55.0, "x"), _spec(2, "box", 100.0),
             _spec(3, "cylinder", 170.0, (1.0, 1.0, 0.0))]
    plist = tmp_path / "specs.json"
    ev.save_specs(str(plist), specs)
    fail_idx = 2

    calls = []

    def wrapped(params, batch, config):
        out = dict(pipeline_infer(params, batch, config))
        # pair 2 is the third sample of the first batch (batch size 3)
        if batch["query_rgb"].shape[0] == BATCH and len(calls) in (0, 1):
            v = np.array(out["valid"])
            v[fail_idx] = False
            T = np.array(out["T_query"])
            T[fail_idx] = batch["T_ref"][fail_idx]
            st = np.array(out["status"])
            st[fail_idx] = NO_CONSENSUS
            conf = np.array(out["confidence"])
            conf[fail_idx] = 0.0
            out["valid"], out["T_query"], out["status"], out["confidence"] = v, T, st, conf
        calls.append((batch, out))
        return out

    out_dir = tmp_path / "out"
    doc = ev.run("synthetic", out=str(out_dir), pair_list=str(plist), config=CFG, hw=HW,
                 batch_size=BATCH, progress=False, verbose=False, infer_fn=wrapped)

    # 4 pairs -> batches of 3 + 1 (padded to 3); plus one untimed warm-up call
    assert len(calls) == 3
    timed = [calls[1], calls[2]]
    est_T = np.concatenate([np.asarray(timed[0][1]["T_query"]),
                            np.asarray(timed[1][1]["T_query"])[:1]])
    est_valid = np.concatenate([np.asarray(timed[0][1]["valid"]),
                                np.asarray(timed[1][1]["valid"])[:1]])
    est_status = np.concatenate([np.asarray(timed[0][1]["status"]),
                                 np.asarray(timed[1][1]["status"])[:1]])
    est_conf = np.concatenate([np.asarray(timed[0][1]["confidence"]),
                               np.asarray(timed[1][1]["confidence"])[:1]])
    assert not est_valid[fail_idx]
    assert ((est_status == OK) == est_valid).all()

    c = doc["counts"]
    assert c["attempted"] == 4 and c["valid"] + c["failed"] == 4
    assert c["failed"] == int((~est_valid).sum()) >= 1
    assert doc["overall"]["count"] == 4 and doc["overall"]["valid_count"] == c["valid"]
    # --- failures by status: every failure code listed, adding up to the failed pairs
    fbs = c["failures_by_status"]
    assert list(fbs) == list(STATUS_NAMES[1:]) and sum(fbs.values()) == c["failed"]
    for name in STATUS_NAMES[1:]:
        assert fbs[name] == sum(STATUS_NAMES[k] == name for k in est_status)
    assert fbs["no_consensus"] >= 1
    assert doc["overall"]["failures_by_status"] == fbs and doc["overall"]["failed"] == c["failed"]
    assert sum(sum(b["failures_by_status"].values()) for b in doc["by_bin"].values()) == c["failed"]

    # --- BOP CSV: header, valid estimates only, R / t (mm) equal infer's output
    rows = _csv_rows(doc["files"]["bop_csv"])
    assert rows[0] == ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]
    body = rows[1:]
    assert len(body) == int(est_valid.sum()) == c["bop_csv_rows"]
    kinds = [s.kind for s in specs]
    written = {int(r[0]): r for r in body}
    assert fail_idx not in written
    for i in np.nonzero(est_valid)[0]:
        r = written[int(i)]
        assert int(r[1]) == 0 and int(r[2]) == synth.OBJECT_KINDS.index(kinds[i]) + 1
        R = np.array([float(x) for x in r[4].split(" ")])
        t = np.array([float(x) for x in r[5].split(" ")])
        assert R.shape == (9,) and t.shape == (3,)
        np.testing.assert_allclose(R.reshape(3, 3), est_T[i, :3, :3], atol=1e-6)
        np.testing.assert_allclose(t, est_T[i, :3, 3] * 1000.0, atol=1e-3)
        assert 0.0 <= float(r[3]) <= 1.0 and float(r[6]) > 0.0
        assert float(r[3]) == pytest.approx(float(est_conf[i]), abs=1e-6)  # score = confidence
    back = ev.read_bop_csv(doc["files"]["bop_csv"])
    assert len(back) == len(body)

    # --- every attempted pair is in per_pair.csv, failures included
    pp = _csv_rows(doc["files"]["per_pair_csv"])
    head, prow = pp[0], pp[1:]
    assert len(prow) == 4
    col = {k: head.index(k) for k in ("pair", "valid", "bin", "geodesic_deg", "re_deg",
                                      "status", "confidence", "false_valid")}
    assert [int(r[col["valid"]]) for r in prow] == est_valid.astype(int).tolist()
    assert [r[col["status"]] for r in prow] == [STATUS_NAMES[k] for k in est_status]
    assert prow[fail_idx][col["re_deg"]] == "inf"
    assert prow[fail_idx][col["status"]] == "no_consensus"
    assert float(prow[fail_idx][col["confidence"]]) == 0.0
    jl = [json.loads(x) for x in open(doc["files"]["per_pair_jsonl"])]
    assert len(jl) == 4 and jl[fail_idx]["valid"] is False and jl[fail_idx]["mssd"] is None
    assert jl[fail_idx]["status"] == "no_consensus" and jl[fail_idx]["false_valid"] is False
    # false valid = valid with rotation error > 30 deg (asymmetric objects: re_sym == re)
    for rec in jl:
        if rec["valid"]:
            assert rec["re_sym"] == pytest.approx(rec["re"], abs=1e-9)
            assert rec["false_valid"] == (math.degrees(rec["re"]) > 30.0)
    assert c["false_valid"] == sum(rec["false_valid"] for rec in jl) == \
        doc["overall"]["false_valid"]

    # --- bins and geodesic distances, computed here from the specs and the GT poses
    for r, s in zip(prow, specs):
        assert int(r[col["bin"]]) == int(s.angle_deg // 45)
        assert float(r[col["geodesic_deg"]]) == pytest.approx(s.angle_deg, abs=1e-3)
    assert [b["count"] for b in doc["by_bin"].values()] == [1, 1, 1, 1]

    # --- summary fields: recalls in [0, 1], AR = mean of the three
    o = doc["overall"]
    for k in ("ar", "ar_vsd", "ar_mssd", "ar_mspd", "add_0.1d"):
        assert 0.0 <= o[k] <= 1.0
    assert o["ar"] == pytest.approx((o["ar_vsd"] + o["ar_mssd"] + o["ar_mspd"]) / 3)
    # the 10 degree pair is easy for SIFT with exact depth: accurate, counted correct
    assert est_valid[0]
    e0 = jl[0]
    assert math.degrees(e0["re"]) < 3.0 and e0["mssd"] < 0.05 * e0["diameter"]
    assert o["ar_mssd"] >= 0.25 - 1e-9        # at least that pair at every threshold
    saved = json.loads((out_dir / "summary.json").read_text())
    assert saved["counts"] == doc["counts"]
    # the registration in the setting; no weights record when run is given none
    assert saved["setting"] == doc["setting"] and doc["setting"]["registration"] == "ransac"
    assert "weights" not in doc["setting"]
    md = (out_dir / "summary.md").read_text()
    assert md.startswith("# Evaluation: synthetic\n\nRegistration: RANSAC (weighted "
                         "Procrustes), then the dense verification.\n\nPairs attempted 4")
    assert "| Matcher | Depth | AR | VSD | MSSD | MSPD | ADD |" in md
    assert "| SIFT | Manual (GT) |" in md and "[3pi/4, pi]" in md
    assert "## Failures by status" in md and f"| no_consensus | {fbs['no_consensus']} |" in md
    assert f"| **failed (total)** | {c['failed']} |" in md
    assert "| pairs | valid | false valid |" in md
    # per-object table named by the mesh kinds (obj_id = 1 + index in OBJECT_KINDS)
    by_obj_md = md.split("## By object")[1]
    for k in set(kinds):
        assert f"| {k} | {kinds.count(k)} |" in by_obj_md
    assert doc["object_names"] == {str(synth.OBJECT_KINDS.index(k) + 1): k for k in kinds}
    assert os.path.basename(doc["files"]["bop_csv"]) == "singref6d-sift-oracle_synthetic-test.csv"
    assert (out_dir / "recall_curves.png").read_bytes()[:8] == PNG
    # the pair list written is the one given
    assert [s.to_json() for s in ev.load_specs(doc["files"]["pairs"])] == \
        [s.to_json() for s in specs]


def test_run_checks_its_weights_record_before_running(tmp_path):
    calls = []

    def infer_fn(params, batch, config):
        calls.append(1)
        raise AssertionError("nothing runs for a bad weights record")

    out = tmp_path / "never"
    for weights, match in (
            ({"pointdsc": "w.npz"}, r"weights: got pointdsc='w.npz' with "
                                    r"config.registration='ransac', expected pointdsc=None"),
            ({"loftr": "l.npz", "depth": None}, r"weights: got loftr='l.npz' with "
                                                r"config.matcher='sift'"),
            ({"dav2": "d.npz"}, r"weights: got the keys \['dav2'\], expected some of"),
            (["w.npz"], r"weights: got a list, expected a mapping")):
        for preset in (None, "depth-noise"):
            with pytest.raises(ValueError, match=match):
                ev.run("synthetic", out=str(out), n_pairs=1, config=CFG, hw=HW,
                       preset=preset, progress=False, verbose=False, infer_fn=infer_fn,
                       weights=weights)
    assert not calls and not out.exists()
    # the sentence of a PointDSC setting, with and without its weights recorded
    pdsc = {"registration": "pointdsc", "verify": False}
    assert ev.report.registration_line(pdsc) == \
        "Registration: PointDSC, its pose alone (no dense verification)."
    assert ev.report.registration_line({**pdsc, "verify": True, "weights": {
        **NO_WEIGHTS, "pointdsc": "p.npz", "loftr": "l.npz"}}) == (
        "Registration: PointDSC (weights `p.npz`), its refined pose and best seeds joining "
        "RANSAC's hypotheses in the dense verification. Weights: LoFTR `l.npz`.")
    assert ev.report.registration_line({"verify": True}) is None     # an older summary


def test_viewpoint_gap_preset(tmp_path, pipeline_infer):
    # pair 0 (axis x, 20 deg) is made a constructed false-valid pose: valid, status ok, but
    # its rotation is 120 deg about z away from the reference's (>= 100 deg from the truth)
    calls = []

    def wrapped(params, batch, config):
        out = dict(pipeline_infer(params, batch, config))
        if len(calls) < 2:                          # warm-up + timed call of batch 0
            T = np.array(out["T_query"])
            T[0] = batch["T_ref"][0]
            T[0, :3, :3] = T[0, :3, :3] @ Rotation.from_rotvec(
                [0, 0, math.radians(120)]).as_matrix()
            v, st, cf = (np.array(out[k]) for k in ("valid", "status", "confidence"))
            v[0], st[0], cf[0] = True, OK, 0.9
            out.update(T_query=T, valid=v, status=st, confidence=cf)
        calls.append(1)
        return out

    doc = ev.run("synthetic", out=str(tmp_path), preset="viewpoint-gap", n_pairs=1,
                 angles=(20.0, 90.0), config=CFG, hw=HW, batch_size=BATCH, progress=False,
                 verbose=False, infer_fn=wrapped)
    assert doc["counts"]["attempted"] == 4
    jl = [json.loads(x) for x in open(tmp_path / "per_pair.jsonl")]
    assert jl[0]["valid"] and jl[0]["false_valid"] and math.degrees(jl[0]["re"]) > 90
    n_fv = sum(r["false_valid"] for r in jl)
    assert n_fv >= 1 and doc["counts"]["false_valid"] == n_fv == doc["overall"]["false_valid"]
    vg = doc["viewpoint_gap"]
    assert vg["cells"]["x"]["20"]["false_valid"] == 1
    assert sum(c["false_valid"] for cs in vg["cells"].values() for c in cs.values()) == n_fv
    assert vg["false_valid"] == n_fv
    assert sum(vg["failures_by_status"].values()) == doc["counts"]["failed"] == \
        sum(sum(c["failures_by_status"].values()) for cs in vg["cells"].values()
            for c in cs.values())
    g = json.loads((tmp_path / "viewpoint_gap.json").read_text())
    assert g["axes"] == ["x", "z"] and g["angles"] == [20.0, 90.0]
    for ax in ("x", "z"):
        assert sorted(g["cells"][ax]) == ["20", "90"]
        assert all(c["count"] == 1 for c in g["cells"][ax].values())
    md = (tmp_path / "viewpoint_gap.md").read_text().splitlines()
    tab = [ln for ln in md if ln.startswith("| X |") or ln.startswith("| Z |")]
    assert len(tab) == 6                      # AR/ADD, median-error and false-valid tables
    assert len(tab[0].strip("|").split("|")) == 1 + 2 * 2
    assert tab[4].startswith("| X | 1/1")      # the constructed false-valid pose, cell x/20
    assert any("False-valid poses" in ln for ln in md)
    assert (tmp_path / "viewpoint_gap.png").read_bytes()[:8] == PNG
    assert "## Viewpoint gap (rotation of the query camera about the world axis)\n" in \
        (tmp_path / "summary.md").read_text()
    # the paper's set-up: the query camera is the reference camera rotated about the
    # world (object) axis through the object; checked on the written GT poses
    specs = ev.load_specs(str(tmp_path / "pairs.json"))
    for rec, s in zip(jl, specs):
        assert rec["tag_axis"] == s.axis_name
        Tq = np.asarray(rec["T_gt"])
        Tr = synth.look_at_pose(s.distance, s.azimuth_deg, s.elevation_deg, s.roll_deg)
        rot = Rotation.from_rotvec(math.radians(s.angle_deg) * np.eye(3)["xyz".index(
            s.axis_name)]).as_matrix()
        np.testing.assert_allclose(_cam_centre(Tq), rot @ _cam_centre(Tr), atol=1e-5)
        assert math.degrees(rec["geodesic_rad"]) == pytest.approx(s.angle_deg, abs=1e-3)
        # reference camera near the (1, 1, 1) direction
        d = _cam_centre(Tr) / np.linalg.norm(_cam_centre(Tr))
        assert math.degrees(math.acos(np.clip(d @ np.ones(3) / math.sqrt(3), -1, 1))) < 12


# -------------------------------------------------------------------------- BOP tree
def _write_bop(root, hw=HW):
    """Two scenes (different background and brightness, as Toyota-Light's lighting) with
    two views each of obj 1 (the synthetic box, exported in mm) with a 180-degree
    symmetry about z in models_info; returns ``{(scene, im): T_m2c float64}``."""
    sym = np.eye(4)
    sym[:3, :3] = Rotation.from_rotvec([0, 0, math.pi]).as_matrix()
    info = {"1": {"diameter": 155.0, "symmetries_discrete": [sym.reshape(-1).tolist()]}}
    scenes = [[{"T": synth.look_at_pose(0.45, 30.0 + 8 * s + 5 * im, 35.0 - 4 * im, 3.0 * s),
                "background": bg, "gain": gain} for im in range(2)]
              for s, (bg, gain) in enumerate((("grass", 1.0), ("brick", 0.8)), start=1)]
    _, truth = write_bop_tree(root, scenes, hw=hw, models_info=info)
    return {k: T for k, (T, _) in truth.items()}


def test_bop_tree_run_and_stale_pair_list(tmp_path, pipeline_infer):
    root = tmp_path / "tyol"
    truth = _write_bop(root)
    out = tmp_path / "out"
    doc = ev.run("bop", root=str(root), out=str(out), n_pairs=4, seed=3, config=CFG,
                 batch_size=BATCH, progress=False, verbose=False, infer_fn=pipeline_infer,
                 loader_kwargs={"obj_names": {1: "toy_box"}})
    assert doc["counts"]["attempted"] == 4 == doc["pair_stats"]["built"]
    jl = [json.loads(x) for x in open(out / "per_pair.jsonl")]
    pairs = load_pairs(doc["files"]["pairs"]).pairs
    assert len(jl) == len(pairs) == 4
    for rec, p in zip(jl, pairs):
        assert (rec["scene_id"], rec["im_id"]) == (p.query.scene_id, p.query.im_id)
        assert rec["ref_scene_id"] != rec["scene_id"]          # different scene/lighting
        np.testing.assert_allclose(rec["T_gt"], truth[(p.query.scene_id, p.query.im_id)],
                                   atol=1e-6)                   # mm -> m by the loader
        assert rec["diameter"] == pytest.approx(0.155) and rec["symmetric"] is True
        if rec["valid"]:
            assert rec["add_0.1d"] == rec["adds"] <= rec["add"] + 1e-12
    rows = _csv_rows(doc["files"]["bop_csv"])[1:]
    assert len(rows) == doc["counts"]["valid"]
    assert all(int(r[2]) == 1 and int(r[0]) in (1, 2) for r in rows)
    assert list(doc["by_object"]) == ["1"]
    # named after the dataset folder and split; objects named in the tables
    assert os.path.basename(doc["files"]["bop_csv"]) == "singref6d-sift-oracle_tyol-test.csv"
    assert doc["bop_results"] == {"method": "singref6d-sift-oracle", "dataset": "tyol",
                                  "split": "test", "split_type": None}
    assert doc["object_names"] == {"1": "toy_box"}
    assert "| toy_box | 4 |" in (out / "summary.md").read_text().split("## By object")[1]
    # per-image time: the sum over that image's pairs (from per_pair), on each of its rows
    want = {}
    for rec in jl:
        k = (rec["scene_id"], rec["im_id"])
        want[k] = want.get(k, 0.0) + rec["time_s"]
    for r in rows:
        assert float(r[6]) == pytest.approx(want[(int(r[0]), int(r[1]))], rel=1e-6)
    # the easy pairs (<= ~20 deg apart, exact depth) are solved
    assert doc["counts"]["valid"] >= 3 and doc["overall"]["ar"] > 0.5

    # a pair list that names an image not in the dataset is rejected, naming the pair
    d = json.loads(open(doc["files"]["pairs"]).read())
    d["pairs"][1]["ref"]["im_id"] = 9
    bad = tmp_path / "bad_pairs.json"
    bad.write_text(json.dumps(d))
    with pytest.raises(DatasetError, match=r"pairs\[1\]\.ref.*image 9"):
        ev.open_pairs("bop", root=str(root), pair_list=str(bad))


# ------------------------------------------------------------------ small unit checks
def _sample(i, hw):
    z = np.zeros(hw, np.float32)
    return ev.EvalSample(index=i, scene_id=i, im_id=0, obj_id=1, ref_key=(i, 1, 0),
                         query_rgb=np.full(hw + (3,), i, np.uint8), query_mask=z > 0,
                         query_depth=z, K_query=np.eye(3, dtype=np.float32),
                         T_gt=np.eye(4, dtype=np.float32), ref_rgb=np.zeros(hw + (3,), np.uint8),
                         ref_mask=z > 0, ref_depth=z, K_ref=np.eye(3, dtype=np.float32),
                         T_ref=np.eye(4, dtype=np.float32), geodesic=0.0, bin=0)


def test_make_batches_groups_by_shape_and_pads():
    ss = [_sample(0, (32, 40)), _sample(1, (32, 40)), _sample(2, (32, 40)),
          _sample(3, (48, 40)), _sample(4, (32, 40))]
    got = list(ev.make_batches(ss, 2))
    assert [[s.index for s in g] for g, _ in got] == [[0, 1], [2], [3], [4]]
    for g, b in got:
        assert b["query_rgb"].shape[0] == 2
        assert b["query_rgb"].shape[1:3] == g[0].query_rgb.shape[:2]
    b = got[1][1]                                    # [2] padded with itself
    assert (b["query_rgb"][1] == 2).all() and (b["query_rgb"][0] == 2).all()
    with pytest.raises(ValueError, match="batch_size"):
        list(ev.make_batches(ss, 0))


def test_pipeline_from_args_loads_weights_lazily(tmp_path):
    calls = []

    def fake_load(**kw):                  # singref6d_jax.load_params' return shape
        calls.append(kw)
        return ({"depth": {}, "scaler": {}},
                PipelineConfig(depth="learned", matcher="sift", depth_model="cfg-from-sidecar",
                               crop_size=128))

    cfg, params = ev.pipeline_from_args("oracle", "sift", load_params=fake_load)
    assert params is None and calls == [] and (cfg.depth, cfg.matcher) == ("oracle", "sift")
    with pytest.raises(ValueError, match="depth_weights.*--depth-weights"):
        ev.pipeline_from_args("learned", "sift", load_params=fake_load)
    w = tmp_path / "d.npz"
    w.write_bytes(b"x")
    with pytest.raises(ValueError, match="scaler_ckpt.*does not exist"):
        ev.pipeline_from_args("learned", "sift", depth_weights=str(w),
                              scaler_ckpt=str(tmp_path / "nope"), load_params=fake_load)
    cfg, params = ev.pipeline_from_args("learned", "sift", depth_weights=str(w),
                                        scaler_ckpt=str(tmp_path), load_params=fake_load)
    assert calls == [{"depth_weights": str(w), "scaler_ckpt": str(tmp_path),
                      "loftr_weights": None}]
    assert cfg.depth == "learned" and cfg.depth_model == "cfg-from-sidecar"
    assert cfg.crop_size == 128 and cfg.matcher == "sift"     # the loaded config, updated
    assert params == {"depth": {}, "scaler": {}}
    # load_params returns (params, PipelineConfig); any other shape is a clear error
    for bad, what in ((lambda **kw: {"depth": {}}, "a dict"),
                      (lambda **kw: ({}, {"depth_model": "x"}), r"a 2-tuple of \(dict, dict\)")):
        with pytest.raises(ValueError, match=f"load_params: returned {what}, expected "
                           r"\(params, PipelineConfig\)"):
            ev.pipeline_from_args("learned", "sift", depth_weights=str(w), load_params=bad)


def test_bad_arguments_and_files(tmp_path):
    with pytest.raises(ValueError, match="preset"):
        ev.open_pairs("bop", root=str(tmp_path), preset="viewpoint-gap")
    with pytest.raises(ValueError, match="root"):
        ev.open_pairs("synthetic", root=str(tmp_path))
    with pytest.raises(ValueError, match="dataset"):
        ev.open_pairs("kitti")
    with pytest.raises(ValueError, match="angles"):
        ev.viewpoint_gap_specs(1, angles=(0.0,))
    p = tmp_path / "specs.json"
    ev.save_specs(str(p), [_spec(0, "box", 10.0)])
    d = json.loads(p.read_text())
    del d["pairs"][0]["angle_deg"]
    p.write_text(json.dumps(d))
    with pytest.raises(DatasetError, match="pairs\\[0\\].*angle_deg"):
        ev.load_specs(str(p))
    c = tmp_path / "r.csv"
    c.write_text("scene_id,im_id,obj_id,score,R,t\n")
    with pytest.raises(ValueError, match="header"):
        ev.read_bop_csv(str(c))
    c.write_text("scene_id,im_id,obj_id,score,R,t,time\n1,0,1,0.5,1 0 0 0 1 0 0 0,0 0 1,0.1\n")
    with pytest.raises(ValueError, match="line 2.*R has 8"):
        ev.read_bop_csv(str(c))


def test_command_line(tmp_path, pipeline_infer, monkeypatch, capsys):
    import runpy
    import sys
    from pathlib import Path

    # the script run as __main__ in this process (an interpreter start with JAX is ~3 s)
    script = Path(__file__).resolve().parents[1] / "scripts" / "evaluate.py"
    monkeypatch.setattr(sys, "argv", [str(script), "--help"])
    with pytest.raises(SystemExit) as e:
        runpy.run_path(str(script), run_name="__main__")
    assert e.value.code == 0
    help_text = capsys.readouterr().out
    for flag in ("--dataset", "--root", "--pairs", "--depth", "--matcher", "--preset",
                 "--pair-list", "--depth-weights", "--scaler-ckpt", "--loftr-weights",
                 "--no-verify"):
        assert flag in help_text
    monkeypatch.setattr(pipeline, "infer", pipeline_infer)       # what ev.main runs
    # batch 1: the command's default pose stage at batch 1 is the program of the CLI's and
    # the demo's single pairs (tests/test_cli.py, tests/test_demo.py), compiled once per run
    doc = ev.main(["--dataset", "synthetic", "--pairs", "2", "--seed", "5", "--size",
                   str(HW[0]), str(HW[1]), "--batch-size", "1", "--out",
                   str(tmp_path / "cli"), "--no-progress"])
    assert doc["counts"]["attempted"] == 2 and doc["seed"] == 5
    assert doc["setting"] == {"matcher": "sift", "depth": "oracle", "depth_prior": False,
                              "crop_size": 256, "verify": True, "precision": {},
                              "registration": "ransac", "sift_affine_tilt": 0,
                              "weights": NO_WEIGHTS}
    assert json.loads((tmp_path / "cli" / "summary.json").read_text())["setting"] == \
        doc["setting"]
    assert (tmp_path / "cli" / "summary.md").read_text().startswith(
        "# Evaluation: synthetic\n\nRegistration: RANSAC (weighted Procrustes), then the "
        "dense verification.\n\nPairs attempted 2")
    off = ev.main(["--dataset", "synthetic", "--pairs", "2", "--seed", "5", "--size",
                   str(HW[0]), str(HW[1]), "--batch-size", str(BATCH), "--out",
                   str(tmp_path / "cli_nv"), "--no-progress", "--no-verify"])
    assert off["setting"]["verify"] is False and off["counts"]["attempted"] == 2
    assert off["setting"]["registration"] == "ransac"
    assert "Registration: RANSAC (weighted Procrustes), match-only (no dense verification)." \
        in (tmp_path / "cli_nv" / "summary.md").read_text()
    assert (tmp_path / "cli" / "singref6d-sift-oracle_synthetic-test.csv").exists()
    # ASIFT: recorded in the setting and in the BOP method name; the same pairs, more matches
    af = ev.main(["--dataset", "synthetic", "--pairs", "2", "--seed", "5", "--size",
                  str(HW[0]), str(HW[1]), "--batch-size", str(BATCH), "--out",
                  str(tmp_path / "cli_af"), "--no-progress", "--no-verify",
                  "--sift-affine-tilt", "4"])
    assert af["setting"]["sift_affine_tilt"] == 4 and off["setting"]["sift_affine_tilt"] == 0
    assert (tmp_path / "cli_af" / "singref6d-asift-oracle_synthetic-test.csv").exists()
    n_af = [json.loads(l)["num_matches"] for l in
            (tmp_path / "cli_af" / "per_pair.jsonl").read_text().splitlines()]
    n_off = [json.loads(l)["num_matches"] for l in
             (tmp_path / "cli_nv" / "per_pair.jsonl").read_text().splitlines()]
    assert sum(n_af) > sum(n_off), (n_af, n_off)
    with pytest.raises(ValueError, match="--sift-affine-tilt.*--matcher loftr"):
        ev.main(["--matcher", "loftr", "--sift-affine-tilt", "4", "--out", str(tmp_path / "z")])
    with pytest.raises(ValueError, match="affine_tilt: got -1"):
        ev.main(["--sift-affine-tilt", "-1", "--out", str(tmp_path / "z")])
    with pytest.raises(ValueError, match="--sensor.*only for dataset 'bop'"):
        ev.main(["--sensor", "photoneo", "--out", str(tmp_path / "y")])
    with pytest.raises(ValueError, match="loftr_weights"):
        ev.main(["--matcher", "loftr", "--out", str(tmp_path / "x")])


def test_symmetric_rotation_error_and_failure_table():
    # a box with a 180-degree symmetry about z: the flipped pose is not a false-valid one
    mesh = synth.make_object("box")
    sym = np.eye(4)
    sym[:3, :3] = Rotation.from_rotvec([0, 0, math.pi]).as_matrix()
    model = EvalModel.from_mesh(mesh, symmetries_discrete=[sym])
    T_gt = synth.look_at_pose(0.45, 30.0, 35.0, 0.0).astype(np.float64)
    flipped = T_gt @ sym
    assert math.degrees(rotation_error_rad(flipped, T_gt)) == pytest.approx(180, abs=1e-4)
    assert ev.sym_rotation_error(flipped, T_gt, model) == pytest.approx(0.0, abs=1e-5)
    off = T_gt.copy()
    off[:3, :3] = off[:3, :3] @ Rotation.from_rotvec([math.radians(40), 0, 0]).as_matrix()
    assert math.degrees(ev.sym_rotation_error(off, T_gt, model)) == pytest.approx(40, abs=1e-4)
    # summaries: failures by status add up; false valid counted; the table lists all codes
    recs = [{"valid": True, "false_valid": False, "status": "ok"},
            {"valid": True, "false_valid": True, "status": "ok"},
            {"valid": False, "false_valid": False, "status": "too_few_matches"},
            {"valid": False, "false_valid": False, "status": "too_few_matches"},
            {"valid": False, "false_valid": False, "status": "rejected_by_verification"}]
    counts = {"failures_by_status": {n: 0 for n in STATUS_NAMES[1:]}, "false_valid": 1}
    for r in recs:
        if not r["valid"]:
            counts["failures_by_status"][r["status"]] += 1
    md = ev.failure_table(counts)
    assert "| too_few_matches | 2 |" in md and "| rejected_by_verification | 1 |" in md
    assert "| empty_mask | 0 |" in md and "| **failed (total)** | 3 |" in md
    assert "rotation error > 30°) | 1 |" in md


# --------------------------------------------------------------- BOP results format
def _parse_bop_name(fn):
    """bop_toolkit's file-name rule, written here: METHOD_DATASET-SPLIT[-TYPE].EXT."""
    stem, _, ext = os.path.basename(fn).partition(".")
    method, rest = stem.split("_")                    # exactly one '_' (no optional id)
    info = rest.split("-")
    return method, info[0], info[1], (info[2] if len(info) > 2 else None), ext


def _read_bop_results(path):
    """The BOP 2019 results rules, checked line by line without our reader."""
    text = open(path, newline="").read()
    lines = text.split("\n")
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    out = []
    for ln in lines[1:]:
        if not ln:
            continue
        f = ln.split(",")
        assert len(f) == 7, ln
        for v in f[:3]:
            assert re.fullmatch(r"\d+", v), v               # integer ids
        R = [float(x) for x in f[4].split(" ")]
        t = [float(x) for x in f[5].split(" ")]
        assert len(R) == 9 and len(t) == 3
        out.append({"scene_id": int(f[0]), "im_id": int(f[1]), "obj_id": int(f[2]),
                    "score": float(f[3]), "R": np.array(R).reshape(3, 3),
                    "t": np.array(t), "time": float(f[6])})
    return out


def _rec(scene, im, obj, T, valid, time_s, score=0.5):
    return {"scene_id": scene, "im_id": im, "obj_id": obj, "valid": valid, "score": score,
            "T_est": np.asarray(T).tolist(), "time_s": time_s}


def test_bop_csv_read_back_with_the_format_rules(tmp_path):
    def pose(euler_deg, t_m):
        T = np.eye(4)
        T[:3, :3] = Rotation.from_euler("xyz", euler_deg, degrees=True).as_matrix()
        T[:3, 3] = t_m
        return T

    Ta, Tb = pose([10, -20, 30], [0.1, -0.05, 0.6]), pose([-170, 5, 80], [0.0, 0.02, 1.25])
    Tc = pose([0, 90, 0], [-0.3, 0.3, 0.9])
    # image (1, 0): three pairs from different batches (different shares), one failed;
    # image (1, 3): one pair; image (2, 0): one valid, one failed
    recs = [_rec(1, 0, 5, Ta, True, 0.25, 0.9), _rec(1, 3, 5, Tb, True, 0.0625),
            _rec(1, 0, 7, Tb, True, 0.5, 0.4), _rec(2, 0, 5, Tc, True, 0.03125),
            _rec(1, 0, 5, Tc, False, 0.125, 0.0), _rec(2, 0, 7, Ta, False, 0.25, 0.0)]
    want_time = {(1, 0): 0.875, (1, 3): 0.0625, (2, 0): 0.28125}
    fn = ev.bop_csv_filename(ev.bop_method_name(CFG), "itodd", "test")
    path = tmp_path / fn
    assert ev.write_bop_csv(str(path), recs) == 4
    rows = _read_bop_results(path)
    valid = [r for r in recs if r["valid"]]
    assert len(rows) == len(valid)
    for row, r in zip(rows, valid):
        T = np.asarray(r["T_est"])
        assert (row["scene_id"], row["im_id"], row["obj_id"]) == \
            (r["scene_id"], r["im_id"], r["obj_id"])
        np.testing.assert_allclose(row["R"], T[:3, :3], atol=1e-8)      # row-major
        np.testing.assert_allclose(row["t"], T[:3, 3] * 1000.0, atol=1e-5)  # mm
        assert row["score"] == pytest.approx(r["score"])
        assert row["time"] == pytest.approx(want_time[(r["scene_id"], r["im_id"])])
    # bop_toolkit's check_consistent_timings: one time per image within 1 ms
    first = {}
    for row in rows:
        k = (row["scene_id"], row["im_id"])
        first.setdefault(k, row["time"])
        assert abs(first[k] - row["time"]) <= 0.001
    assert ev.image_times(recs) == pytest.approx(want_time)
    assert _parse_bop_name(fn) == ("singref6d-sift-oracle", "itodd", "test", None, "csv")
    # our reader agrees
    back = ev.read_bop_csv(str(path))
    assert [b["time"] for b in back] == pytest.approx([r["time"] for r in rows])


def test_bop_result_file_names(tmp_path):
    assert ev.bop_method_name(CFG) == "singref6d-sift-oracle"
    from types import SimpleNamespace

    assert ev.bop_method_name(SimpleNamespace(matcher="loftr", depth="learned")) == \
        "singref6d-loftr-learned"
    assert ev.bop_method_name(method="my_method v2.1") == "my-method-v2-1"
    with pytest.raises(ValueError, match="method"):
        ev.bop_method_name(method="__")
    fn = ev.bop_csv_filename("singref6d-sift-oracle", "tless", "test", "primesense")
    assert fn == "singref6d-sift-oracle_tless-test-primesense.csv"
    assert _parse_bop_name(fn) == ("singref6d-sift-oracle", "tless", "test", "primesense",
                                   "csv")
    assert _parse_bop_name(ev.bop_csv_filename("m", "tyol", "test")) == \
        ("m", "tyol", "test", None, "csv")
    for kw, part in ((dict(method="a_b"), "method"), (dict(method="a.b"), "method"),
                     (dict(dataset="tyol_v2"), "dataset"), (dict(dataset="ty-ol"), "dataset"),
                     (dict(split="te.st"), "split"), (dict(split_type="render_reconst"),
                                                      "split_type")):
        args = dict(method="m", dataset="tyol", split="test", split_type=None, **{})
        args.update(kw)
        with pytest.raises(ValueError, match=f"^{part}: got"):
            ev.bop_csv_filename(**args)
    # identity from the BOP tree actually opened: folder name and split folder
    root = tmp_path / "tless"
    _write_bop(root)
    os.rename(root / "test", root / "test_primesense")
    pairs = ev.open_pairs("bop", root=str(root), n_pairs=2,
                          loader_kwargs={"split": "test_primesense"})
    assert ev.result_identity(pairs, "bop") == ("tless", "test", "primesense")
    assert ev.object_names(pairs, [1]) == {1: "obj_1"}        # no names in this tree
    assert ev.result_identity(pairs.pairset, "real275") == ("real275", "test", None)
    # a folder name bop_toolkit cannot parse fails before any inference, naming the fix
    bad = tmp_path / "my_tyol"
    os.rename(root, bad)

    def never(*a, **k):
        raise AssertionError("inference must not start")

    with pytest.raises(ValueError, match=r"dataset: got 'my_tyol'.*--dataset-name"):
        ev.run("bop", root=str(bad), out=str(tmp_path / "o"), n_pairs=2, config=CFG,
               progress=False, verbose=False, infer_fn=never,
               loader_kwargs={"split": "test_primesense"})
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------- package contracts
def test_figures_use_the_figure_api_without_pyplot_or_a_backend_switch(tmp_path, monkeypatch):
    import sys

    import matplotlib

    def no_switch(*a, **k):
        raise AssertionError(f"matplotlib.use{a} called: it switches a notebook's backend")

    monkeypatch.setattr(matplotlib, "use", no_switch)
    monkeypatch.setitem(sys.modules, "matplotlib.pyplot", None)   # importing it fails
    recs = [{"diameter": 0.1, "vsd": [0.1, 0.6], "mssd": 0.02, "mspd_640": 12.0,
             "add_0.1d": 0.005},
            {"diameter": 0.2, "vsd": [1.0, 1.0], "mssd": math.inf, "mspd_640": math.inf,
             "add_0.1d": math.inf}]
    p = ev.plot_recall_curves(recs, str(tmp_path / "r.png"), "title")
    img = cv2.imread(p)
    assert open(p, "rb").read(8) == PNG and img.shape == (396, 1650, 3)   # 15 x 3.6 in @ 110
    assert img.std() > 0                                                 # something drawn
    cell = {"ar": 0.5, "add_0.1d": 0.25, "re_deg_median": 12.0, "valid_count": 1, "count": 2,
            "false_valid": 0}
    doc = {"cells": {"x": {"30": cell, "90": {**cell, "re_deg_median": None}}}}
    p = ev.plot_viewpoint_gap(doc, str(tmp_path / "g.png"))
    assert cv2.imread(p).shape == (396, 1870, 3)                         # 17 x 3.6 in @ 110


def _failing_infer(params, batch, config):
    """A stand-in for infer: every pair fails with no_consensus (no matching cost)."""
    from types import SimpleNamespace

    B = batch["query_rgb"].shape[0]
    return {"valid": np.zeros(B, bool), "status": np.full(B, NO_CONSENSUS, np.int32),
            "confidence": np.zeros(B, np.float32), "T_query": np.asarray(batch["T_ref"]),
            "num_inliers": np.zeros(B, np.int32),
            "matches": SimpleNamespace(valid=np.zeros((B, 8), bool))}


def test_viewpoint_gap_camera_frame_is_named_in_the_summary(tmp_path):
    doc = ev.run("synthetic", out=str(tmp_path / "cam"), preset="viewpoint-gap", n_pairs=1,
                 angles=(30.0,), gap_frame="camera", config=CFG, hw=HW, batch_size=BATCH,
                 progress=False, verbose=False, infer_fn=_failing_infer)
    assert doc["counts"]["attempted"] == 2 and doc["counts"]["failed"] == 2
    md = (tmp_path / "cam" / "summary.md").read_text()
    heading = [ln for ln in md.splitlines() if ln.startswith("## Viewpoint gap")]
    assert heading == ["## Viewpoint gap (rotation of the query camera about the reference "
                       "camera axis)"]
    # the query camera is the reference camera turned about its own axis: R_q = R(a) R_ref
    specs = ev.load_specs(doc["files"]["pairs"])
    for rec, s in zip((json.loads(x) for x in open(doc["files"]["per_pair_jsonl"])), specs):
        assert s.frame == "camera"
        Rr = synth.look_at_pose(s.distance, s.azimuth_deg, s.elevation_deg, s.roll_deg)[:3, :3]
        rot = Rotation.from_rotvec(math.radians(s.angle_deg) * np.eye(3)["xyz".index(
            s.axis_name)]).as_matrix()
        np.testing.assert_allclose(np.asarray(rec["T_gt"])[:3, :3], rot @ Rr, atol=1e-5)
    # a reloaded pair list is described by its own specs, not by the gap_frame default
    ev.run("synthetic", out=str(tmp_path / "again"), preset="viewpoint-gap",
           pair_list=doc["files"]["pairs"], config=CFG, hw=HW, batch_size=BATCH,
           progress=False, verbose=False, infer_fn=_failing_infer)
    assert "about the reference camera axis)" in (tmp_path / "again" / "summary.md").read_text()
    with pytest.raises(ValueError, match="gap_frame: got 'sideways'"):
        ev.summary_markdown(doc, "", "sideways")


def test_real_datasets_open_through_the_registry(tmp_path):
    with pytest.raises(MissingFileError, match="root: missing.*nowhere.*'bop'"):
        ev.open_pairs("bop", root=str(tmp_path / "nowhere"))
    with pytest.raises(ValueError, match="split: got 'test', expected None for dataset "
                       "'clearpose'"):
        ev.open_pairs("clearpose", root=str(tmp_path), loader_kwargs={"split": "test"})


def test_synthetic_meshes_are_kept_per_pair_set():
    a = ev.SyntheticPairs([_spec(0, "box", 10.0)], HW)
    b = ev.SyntheticPairs([_spec(0, "box", 10.0)], HW)
    assert a.mesh("box") is a.mesh("box") and a.mesh("box") is not b.mesh("box")
    np.testing.assert_allclose(a.eval_model(1).pts, np.asarray(a.mesh("box").vertices),
                               atol=0)
    # rendering with the kept mesh equals rendering with a freshly built one
    q1, r1, _ = ev.render_spec(a.specs[0], HW, a.mesh("box"))
    q2, r2, _ = ev.render_spec(a.specs[0], HW)
    assert np.array_equal(q1.rgb, q2.rgb) and np.array_equal(r1.depth, r2.depth)


# ---------------------------------------------------------------- depth-error model
def test_depth_noise_reaches_infer_only_and_ceiling_is_recorded(tmp_path, pipeline_infer):
    """``depth_noise``: the depth ``infer`` sees is the dataset's times the model's factors
    (seeded per pair: the same with another batch size), the samples' depth (ground truth,
    VSD test depth) is untouched, and every record holds its ceiling: the ground-truth
    rotation with the translation the corrupted depths imply (the truth itself for exact
    factors). The sweep preset runs every condition and tabulates them."""
    from singref6d_jax.data.depth_noise import DEPTH_NOISE_CONDITIONS, corrupt_pair

    specs = [_spec(0, "box", 20.0), _spec(1, "mug", 40.0, "x")]
    plist = tmp_path / "specs.json"
    ev.save_specs(str(plist), specs)
    seen = []

    def wrapped(params, batch, config):
        seen.append({k: np.array(batch[k]) for k in ("query_depth", "ref_depth")})
        return pipeline_infer(params, batch, config)

    pairs = ev.open_pairs("synthetic", pair_list=str(plist), hw=HW)
    clean = [(s.query_depth.copy(), s.ref_depth.copy()) for s in pairs]
    noise = "scale=0.05,smooth=0.03,noise=0.002"
    recs, _ = ev.evaluate_pairs(pairs, CFG, batch_size=BATCH, seed=3, progress=False,
                                infer_fn=wrapped, depth_noise=noise)
    from singref6d_jax.data.depth_noise import parse_depth_noise
    m = parse_depth_noise(noise)
    for i, s in enumerate(pairs):
        qd, rd, fq, fr = corrupt_pair(m, *clean[i], seed=3, pair=s.index)
        np.testing.assert_array_equal(seen[-1]["query_depth"][i], qd)
        np.testing.assert_array_equal(seen[-1]["ref_depth"][i], rd)
        assert not np.array_equal(qd, clean[i][0])
        # the ground truth and the test depth are the dataset's
        np.testing.assert_array_equal(s.query_depth, clean[i][0])
        ce = recs[i]["ceiling"]
        assert set(ce) >= {"vsd", "mssd", "mspd_640", "add_0.1d", "T"}
        # the ceiling keeps the true rotation and moves the translation by about the scale
        # error times the distance
        Tc = np.asarray(ce["T"])
        assert rotation_error_rad(Tc[:3, :3], s.T_gt[:3, :3]) < 1e-6
        dt = np.linalg.norm(Tc[:3, 3] - s.T_gt[:3, 3])
        assert 0.01 * 0.45 < dt < 0.2 * 0.45
        exact = ev.ceiling_pose(s, np.ones_like(fq), np.ones_like(fr))
        np.testing.assert_allclose(exact, s.T_gt, atol=1e-6)
    # batch size 1: the same corrupted depths for every pair
    seen.clear()
    ev.evaluate_pairs(pairs, CFG, batch_size=1, seed=3, progress=False, infer_fn=wrapped,
                      depth_noise=noise)
    qd1, _, _, _ = corrupt_pair(m, *clean[1], seed=3, pair=1)
    np.testing.assert_array_equal(seen[-1]["query_depth"][0], qd1)
    s = ev.summarize_records(recs)
    assert 0 <= s["ceiling"]["ar"] <= 1 and s["rot_recall_5"] <= s["rot_recall_15"] <= 1
    # the sweep preset: one run per condition, each in its folder, and the table
    doc = ev.run("synthetic", out=str(tmp_path / "sweep"), pair_list=str(plist),
                 preset="depth-noise", config=CFG, hw=HW, batch_size=BATCH, progress=False,
                 verbose=False, infer_fn=pipeline_infer, weights=NO_WEIGHTS)
    assert list(doc["conditions"]) == list(DEPTH_NOISE_CONDITIONS)
    assert doc["conditions"]["exact"]["depth_noise"] is None
    assert "ceiling" not in doc["conditions"]["exact"]["overall"]
    assert "ceiling" in doc["conditions"]["poor"]["overall"]
    md = (tmp_path / "sweep" / "sweep.md").read_text()
    line = "Registration: RANSAC (weighted Procrustes), then the dense verification."
    assert md.startswith("# Depth-noise sweep\n\n" + line + "\n\n")
    setting = {"matcher": "sift", "depth": "oracle", "depth_prior": False, "crop_size": 256,
               "verify": True, "precision": {}, "registration": "ransac",
               "sift_affine_tilt": 0, "weights": NO_WEIGHTS}
    assert doc["setting"] == setting
    assert json.loads((tmp_path / "sweep" / "sweep.json").read_text())["setting"] == setting
    for name in DEPTH_NOISE_CONDITIONS:
        assert f"| {name} |" in md
        assert (tmp_path / "sweep" / name / "summary.md").read_text().startswith(
            "# Evaluation: synthetic\n\n" + line + "\n\n")
        summary = json.loads((tmp_path / "sweep" / name / "summary.json").read_text())
        assert summary["setting"] == setting
    summ = (tmp_path / "sweep" / "typical" / "summary.md").read_text()
    assert "ceiling AR" in summ and "scale=0.03,smooth=0.03,noise=0.003" in summ
    with pytest.raises(ValueError, match="depth_noise.*preset 'depth-noise'"):
        ev.run("synthetic", out=str(tmp_path / "x"), pair_list=str(plist), preset="depth-noise",
               depth_noise="typical", config=CFG, hw=HW, progress=False, verbose=False)
    with pytest.raises(ValueError, match="--depth-noise"):
        ev.main(["--dataset", "synthetic", "--pairs", "1", "--depth-noise", "blur=2",
                 "--out", str(tmp_path / "y")])


def test_script_reports_bad_options_without_a_traceback(tmp_path, monkeypatch, capsys):
    """``scripts/evaluate.py`` run as a program: a contradictory option set exits 2 with the
    message on stderr (as ``singref6d`` does), before anything is written."""
    from testing.scripts import run_as_program

    out = tmp_path / "never"
    assert run_as_program("evaluate.py", ["--registration", "pointdsc", "--out", out],
                          monkeypatch) == 2
    err = capsys.readouterr().err
    assert err.startswith("evaluate.py: error: --registration pointdsc: needs "
                          "--pointdsc-weights") and "Traceback" not in err
    assert not out.exists()
