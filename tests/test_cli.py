import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from singref6d_jax.data.synthetic import make_pair
from singref6d_jax.geometry import rotation_error


def _write_pair(d, pair, name):
    files = {}
    for side in ("query", "ref"):
        v = getattr(pair, side)
        files[side] = str(d / f"{name}_{side}.png")
        cv2.imwrite(files[side], v.rgb[..., ::-1])
        files[f"{side}_mask"] = str(d / f"{name}_{side}_mask.png")
        cv2.imwrite(files[f"{side}_mask"], v.mask.astype(np.uint8) * 255)
        files[f"{side}_depth"] = str(d / f"{name}_{side}_depth.png")
        cv2.imwrite(files[f"{side}_depth"], np.round(v.depth * 1000).astype(np.uint16))
    files["camera"] = str(d / f"{name}_camera.json")
    (d / f"{name}_camera.json").write_text(json.dumps(
        {"K_query": pair.query.K.tolist(), "K_ref": pair.ref.K.tolist(),
         "T_ref": pair.ref.T_m2c.tolist()}))
    return files


def _run(*args):
    return subprocess.run([sys.executable, "-m", "singref6d_jax", *args], capture_output=True,
                          text=True, timeout=600)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    pairs = [make_pair("box", angle_deg=25, hw=(240, 320), distance=0.3, seed=s) for s in (0, 1)]
    return d, pairs, [_write_pair(d, p, f"p{i}") for i, p in enumerate(pairs)]


def test_pose_single_and_list(files):
    d, pairs, fs = files
    f = fs[0]
    out = d / "pose.json"
    r = _run("pose", "--query", f["query"], "--ref", f["ref"], "--query-mask", f["query_mask"],
             "--ref-mask", f["ref_mask"], "--camera", f["camera"], "--query-depth",
             f["query_depth"], "--ref-depth", f["ref_depth"], "--out", str(out))
    assert r.returncode == 0, r.stderr
    res = json.loads(out.read_text())
    assert res["valid"] and res["depth"] == "oracle" and res["matcher"] == "sift"
    err = np.rad2deg(float(rotation_error(np.asarray(res["T_query"], np.float32), pairs[0].query.T_m2c)))
    assert err < 2.0
    lst = d / "pairs.jsonl"
    lst.write_text("\n".join(json.dumps(x) for x in fs))
    r = _run("pose", "--list", str(lst), "--out", str(d / "many.json"))
    assert r.returncode == 0, r.stderr
    many = json.loads((d / "many.json").read_text())
    assert len(many) == 2 and all(m["valid"] for m in many)
    assert "2/2 poses valid" in r.stdout


def test_match_sift_writes_npz_and_png(files):
    d, _, fs = files
    f = fs[0]
    r = _run("match", f["query"], f["ref"], "--query-mask", f["query_mask"], "--ref-mask",
             f["ref_mask"], "--out", str(d / "m"))
    assert r.returncode == 0, r.stderr
    z = np.load(d / "m" / "matches.npz")
    assert z["valid"].sum() > 10 and z["kpts0"].shape[1] == 2
    assert (d / "m" / "matches.png").stat().st_size > 10_000


def test_clear_errors(files):
    d, _, fs = files
    f = fs[0]
    r = _run("pose", "--query", f["query"], "--ref", f["ref"], "--query-mask", f["query_mask"],
             "--ref-mask", f["ref_mask"], "--camera", f["camera"], "--out", str(d / "x.json"))
    assert r.returncode == 2 and "query_depth" in r.stderr      # oracle depth needs depth files
    r = _run("pose", "--query", str(d / "nope.png"), "--ref", f["ref"], "--query-mask",
             f["query_mask"], "--ref-mask", f["ref_mask"], "--camera", f["camera"])
    assert r.returncode == 2 and "nope.png" in r.stderr
    bad = d / "bad_camera.json"
    bad.write_text(json.dumps({"K_query": np.eye(3).tolist()}))
    r = _run("pose", "--query", f["query"], "--ref", f["ref"], "--query-mask", f["query_mask"],
             "--ref-mask", f["ref_mask"], "--camera", str(bad), "--query-depth",
             f["query_depth"], "--ref-depth", f["ref_depth"])
    assert r.returncode == 2 and "K_ref" in r.stderr
    r = _run("depth", f["query"])
    assert r.returncode == 2 and "--depth-weights" in r.stderr
