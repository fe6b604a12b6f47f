import json
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest

from singref6d_jax import cli
from singref6d_jax.data.synthetic import make_pair
from singref6d_jax.geometry import rotation_error
from singref6d_jax.status import STATUS_NAMES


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
    assert res["status"] == "ok" and 0.0 < res["confidence"] <= 1.0
    assert "pose: ok, confidence" in r.stdout
    err = np.rad2deg(float(rotation_error(np.asarray(res["T_query"], np.float32), pairs[0].query.T_m2c)))
    assert err < 2.0
    lst = d / "pairs.jsonl"
    lst.write_text("\n".join(json.dumps(x) for x in fs))
    r = _run("pose", "--list", str(lst), "--out", str(d / "many.json"))
    assert r.returncode == 0, r.stderr
    many = json.loads((d / "many.json").read_text())
    assert len(many) == 2 and all(m["valid"] for m in many)
    assert all(m["status"] == "ok" and 0.0 < m["confidence"] <= 1.0 for m in many)
    assert "2/2 poses valid" in r.stdout and "failures by status" not in r.stdout


_ERROR_NUMBER = re.compile(r"(error|err)\W*[-+]?\d|\d\s*(deg|°|mm)\b", re.I)


def test_pose_invalid_pair_reports_status_not_errors(files):
    d, _, fs = files
    bad = dict(fs[1])
    bad["query_mask"] = str(d / "empty_mask.png")          # no object pixel: cannot be solved
    cv2.imwrite(bad["query_mask"], np.zeros((240, 320), np.uint8))
    lst = d / "mixed.json"
    lst.write_text(json.dumps([fs[0], bad]))
    r = _run("pose", "--list", str(lst), "--out", str(d / "mixed_out.json"))
    assert r.returncode == 0, r.stderr
    res = json.loads((d / "mixed_out.json").read_text())
    assert [x["valid"] for x in res] == [True, False]
    assert res[0]["status"] == "ok"
    st = res[1]["status"]
    assert st in STATUS_NAMES[1:] and res[1]["confidence"] == 0.0
    assert f"pair 1 ({bad['query']}): invalid: {st}" in r.stdout
    assert "1/2 poses valid" in r.stdout and f"failures by status: {st} 1" in r.stdout
    assert not _ERROR_NUMBER.search(r.stdout), r.stdout
    # a single invalid pair: the status is printed, no error numbers
    r = _run("pose", "--query", bad["query"], "--ref", bad["ref"], "--query-mask",
             bad["query_mask"], "--ref-mask", bad["ref_mask"], "--camera", bad["camera"],
             "--query-depth", bad["query_depth"], "--ref-depth", bad["ref_depth"], "--out",
             str(d / "one_bad.json"))
    assert r.returncode == 0, r.stderr
    one = json.loads((d / "one_bad.json").read_text())
    assert one["valid"] is False and one["status"] == st and one["confidence"] == 0.0
    assert f"pose: invalid: {st}" in r.stdout and "0/1 poses valid" in r.stdout
    assert not _ERROR_NUMBER.search(r.stdout), r.stdout


def _camera_with(base, field, fn):
    cam = json.loads(open(base).read())
    a = np.asarray(cam[field], np.float64)
    fn(a)
    cam[field] = a.tolist()
    return cam


def _set(i, v):
    def f(a):
        a[i] = v
    return f


def _mul(sl, v):
    def f(a):
        a[sl] *= v
    return f


@pytest.mark.parametrize("field, fn, msg", [
    ("T_ref", _mul((slice(0, 3), slice(0, 3)), 2.0),
     r"got a rotation block that is not orthonormal \(max \|R\^T R - I\| = 3"),
    ("T_ref", _mul((slice(0, 3), 2), -1.0), r"got a reflection \(det\(R\) = -1"),
    ("T_ref", _set(3, 1.0), r"got bottom row \[1, 1, 1, 1\], expected \[0, 0, 0, 1\]"),
    ("T_ref", _set((0, 1), np.nan), r"got a non-finite entry"),
    ("K_query", _set((0, 0), -500.0), r"got fx = K\[0, 0\] = -500, expected a positive"),
    ("K_ref", _set((1, 1), -480.0), r"got fy = K\[1, 1\] = -480, expected a positive"),
    ("K_query", _set((2, 0), 0.5), r"got last row \[0\.5, 0, 1\], expected \[0, 0, 1\]"),
    ("K_ref", _set((0, 2), np.inf), r"got a non-finite entry"),
])
def test_camera_reader_rejects_non_rigid_inputs(files, field, fn, msg):
    d, _, fs = files
    path = d / f"bad_{field}.json"
    path.write_text(json.dumps(_camera_with(fs[0]["camera"], field, fn)))   # NaN/inf as JSON
    with pytest.raises(ValueError, match=re.escape(f"{path}: field {field}") + ": " + msg):
        cli._read_camera(path)


def test_camera_reader_error_through_main(files, capsys, monkeypatch):
    d, _, fs = files
    f = fs[0]
    path = d / "reflected.json"
    path.write_text(json.dumps(_camera_with(f["camera"], "T_ref",
                                            _mul((slice(0, 3), 0), -1.0))))
    monkeypatch.setattr(cli, "_enable_compilation_cache", lambda: None)
    rc = cli.main(["pose", "--query", f["query"], "--ref", f["ref"], "--query-mask",
                   f["query_mask"], "--ref-mask", f["ref_mask"], "--camera", str(path),
                   "--query-depth", f["query_depth"], "--ref-depth", f["ref_depth"],
                   "--out", str(d / "never.json")])
    err = capsys.readouterr().err
    assert rc == 2 and f"{path}: field T_ref: got a reflection" in err
    assert not (d / "never.json").exists()
    ok = cli._read_camera(f["camera"])                      # the valid file passes unchanged
    assert ok["T_ref"].dtype == np.float32 and ok["K_query"].shape == (3, 3)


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
