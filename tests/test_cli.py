import json
from pathlib import Path
import re
import subprocess
import sys
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from singref6d_jax import cli, pipeline
from singref6d_jax.data.synthetic import make_pair
from singref6d_jax.geometry import rotation_error
from singref6d_jax.status import STATUS_NAMES
from testing.reuse import reusing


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
    """The command in a fresh interpreter (``python -m singref6d_jax``): the entry point
    (the other tests call ``cli.main`` in this process, sharing its compiled programs)."""
    return subprocess.run([sys.executable, "-m", "singref6d_jax", *args], capture_output=True,
                          text=True, timeout=600)


@pytest.fixture
def run(capsys):
    """The command through ``cli.main`` in this process (what a subprocess would return:
    exit code, stdout, stderr), sharing this process's compiled programs."""
    def in_process(*args):
        capsys.readouterr()
        try:
            rc = cli.main([str(a) for a in args])
        except SystemExit as e:                      # argparse's own errors
            rc = e.code
        out = capsys.readouterr()
        return SimpleNamespace(returncode=rc, stdout=out.out, stderr=out.err)
    return in_process


@pytest.fixture(scope="module", autouse=True)
def _reused_poses():
    """``cli.main`` runs ``pipeline.infer`` once per pair, and pair 0 is in several lists
    here: each distinct pair is posed once (``testing.reuse``)."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(pipeline, "infer", reusing(pipeline.infer))
        yield


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    pairs = [make_pair("box", angle_deg=25, hw=(240, 320), distance=0.3, seed=s) for s in (0, 1)]
    return d, pairs, [_write_pair(d, p, f"p{i}") for i, p in enumerate(pairs)]


def test_pose_single_and_list(files, run):
    d, pairs, fs = files
    f = fs[0]
    out = d / "pose.json"
    r = run("pose", "--query", f["query"], "--ref", f["ref"], "--query-mask", f["query_mask"],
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
    r = run("pose", "--list", str(lst), "--out", str(d / "many.json"))
    assert r.returncode == 0, r.stderr
    many = json.loads((d / "many.json").read_text())
    assert len(many) == 2 and all(m["valid"] for m in many)
    assert all(m["status"] == "ok" and 0.0 < m["confidence"] <= 1.0 for m in many)
    assert "2/2 poses valid" in r.stdout and "failures by status" not in r.stdout


def test_entry_point_exit_status_and_messages(files):
    """``python -m singref6d_jax`` in a fresh interpreter (the entry point; the other tests
    run the same ``cli.main`` in this process): a missing input exits with status 2 and the
    command's error naming the file, no traceback."""
    d, _, fs = files
    f = fs[0]
    missing = str(d / "no_such_query.png")
    r = _run("pose", "--query", missing, "--ref", f["ref"], "--query-mask", f["query_mask"],
             "--ref-mask", f["ref_mask"], "--camera", f["camera"])
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert f"singref6d pose: error: image not found: {missing}" in r.stderr
    assert "Traceback" not in r.stderr and r.stdout == ""


def test_pose_list_checks_every_file_before_posing(files, run, monkeypatch):
    """A list whose last pair names a missing file fails before any weights are loaded or any
    pair is posed (nothing written), with the reader's error naming the file."""
    d, _, fs = files
    lst = d / "typo.json"
    missing = str(d / "no_such_mask.png")
    lst.write_text(json.dumps([fs[0], {**fs[1], "ref_mask": missing}]))
    monkeypatch.setattr(cli, "_pipeline", lambda args: pytest.fail("weights loaded"))
    r = run("pose", "--list", str(lst), "--out", str(d / "typo_out.json"))
    assert r.returncode == 2 and not (d / "typo_out.json").exists()
    assert f"singref6d pose: error: mask not found: {missing}" in r.stderr
    lst.write_text(json.dumps([{**fs[0], "camera": str(d)}]))
    r = run("pose", "--list", str(lst), "--out", str(d / "typo_out.json"))
    assert r.returncode == 2 and f"--camera {d}: is a directory, expected a JSON file" in r.stderr


_ERROR_NUMBER = re.compile(r"(error|err)\W*[-+]?\d|\d\s*(deg|°|mm)\b", re.I)


def test_pose_invalid_pair_reports_status_not_errors(files, run):
    d, _, fs = files
    bad = dict(fs[1])
    bad["query_mask"] = str(d / "empty_mask.png")          # no object pixel: cannot be solved
    cv2.imwrite(bad["query_mask"], np.zeros((240, 320), np.uint8))
    lst = d / "mixed.json"
    lst.write_text(json.dumps([fs[0], bad]))
    r = run("pose", "--list", str(lst), "--out", str(d / "mixed_out.json"))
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
    r = run("pose", "--query", bad["query"], "--ref", bad["ref"], "--query-mask",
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


def test_match_sift_writes_npz_and_png(files, run):
    d, _, fs = files
    f = fs[0]
    r = run("match", f["query"], f["ref"], "--query-mask", f["query_mask"], "--ref-mask",
             f["ref_mask"], "--out", str(d / "m"))
    assert r.returncode == 0, r.stderr
    z = np.load(d / "m" / "matches.npz")
    assert z["valid"].sum() > 10 and z["kpts0"].shape[1] == 2
    assert (d / "m" / "matches.png").stat().st_size > 10_000


def test_clear_errors(files, run):
    d, _, fs = files
    f = fs[0]
    r = run("pose", "--query", f["query"], "--ref", f["ref"], "--query-mask", f["query_mask"],
             "--ref-mask", f["ref_mask"], "--camera", f["camera"], "--out", str(d / "x.json"))
    assert r.returncode == 2 and "query_depth" in r.stderr      # oracle depth needs depth files
    r = run("pose", "--query", str(d / "nope.png"), "--ref", f["ref"], "--query-mask",
             f["query_mask"], "--ref-mask", f["ref_mask"], "--camera", f["camera"])
    assert r.returncode == 2 and "nope.png" in r.stderr
    bad = d / "bad_camera.json"
    bad.write_text(json.dumps({"K_query": np.eye(3).tolist()}))
    r = run("pose", "--query", f["query"], "--ref", f["ref"], "--query-mask", f["query_mask"],
             "--ref-mask", f["ref_mask"], "--camera", str(bad), "--query-depth",
             f["query_depth"], "--ref-depth", f["ref_depth"])
    assert r.returncode == 2 and "K_ref" in r.stderr
    r = run("depth", f["query"])
    assert r.returncode == 2 and "--depth-weights" in r.stderr


# ----------------------------------------------------------------- help, BOP inputs, outputs

def _all_parsers(p, name="singref6d"):
    yield name, p
    for n, sp in cli._subparsers(p).items():
        yield from _all_parsers(sp, f"{name} {n}")


def test_every_option_has_help_and_each_help_ends_with_examples(capsys):
    import argparse

    ap = cli.build_parser()
    names = []
    for name, p in _all_parsers(ap):
        names.append(name)
        undocumented = [a.dest for a in p._actions if not a.help]
        assert undocumented == [], f"{name}: options without help: {undocumented}"
        if name == "singref6d":
            continue
        assert p.formatter_class is argparse.RawDescriptionHelpFormatter, name
        with pytest.raises(SystemExit) as e:
            ap.parse_args(name.split()[1:] + ["--help"])
        assert e.value.code == 0
        text = capsys.readouterr().out
        tail = text.rstrip().split("\n\nexamples:\n")
        assert len(tail) == 2, f"{name}: --help has no trailing examples section"
        lines = tail[1].splitlines()
        assert lines and all(ln.startswith("  ") for ln in lines), name
        assert any(ln.strip().startswith("singref6d " + name.split()[1]) for ln in lines), name
    assert {"singref6d pose", "singref6d depth", "singref6d match", "singref6d demo",
            "singref6d weights convert"} <= set(names)
    with pytest.raises(SystemExit):
        ap.parse_args(["pose", "--help"])
    text = capsys.readouterr().out
    for needle in ("K_query", "T_ref", "cam_K", "depth_scale", "cam_R_m2c", "cam_t_m2c",
                   "MILLIMETRES", "METRES", "--im-id", "--ref-im-id", "--obj-id"):
        assert needle in text, needle


def _bop_files(d, pair, q_id=5, r_id=1, obj_id=3, units_mm=0.1):
    """Pair written as a BOP scene: depth PNGs in units of ``units_mm`` mm, a whole
    scene_camera.json (query image q_id, reference r_id) and scene_gt.json (two objects in
    the reference image)."""
    f = {}
    for side in ("query", "ref"):
        v = getattr(pair, side)
        f[side] = str(d / f"bop_{side}.png")
        cv2.imwrite(f[side], v.rgb[..., ::-1])
        f[f"{side}_mask"] = str(d / f"bop_{side}_mask.png")
        cv2.imwrite(f[f"{side}_mask"], v.mask.astype(np.uint8) * 255)
        f[f"{side}_depth"] = str(d / f"bop_{side}_depth.png")
        cv2.imwrite(f[f"{side}_depth"], np.round(v.depth * 1000 / units_mm).astype(np.uint16))
    cams = {str(q_id): {"cam_K": pair.query.K.reshape(-1).tolist(), "depth_scale": units_mm},
            str(r_id): {"cam_K": pair.ref.K.reshape(-1).tolist(), "depth_scale": units_mm}}
    T = np.asarray(pair.ref.T_m2c, np.float64)
    other = {"cam_R_m2c": np.eye(3).reshape(-1).tolist(), "cam_t_m2c": [0, 0, 900.0],
             "obj_id": obj_id + 1}
    entry = {"cam_R_m2c": T[:3, :3].reshape(-1).tolist(),
             "cam_t_m2c": (T[:3, 3] * 1000).tolist(), "obj_id": obj_id}
    (d / "scene_camera.json").write_text(json.dumps(cams))
    (d / "scene_gt.json").write_text(json.dumps({str(r_id): [other, entry],
                                                 str(q_id): [other]}))
    f["camera"] = str(d / "scene_camera.json")
    f["ref_pose"] = str(d / "scene_gt.json")
    return f, entry, cams


def test_bop_camera_and_ref_pose_forms_read_the_same_pose(tmp_path):
    pair = make_pair("box", angle_deg=25, hw=(60, 80), distance=0.3, seed=0)
    f, entry, cams = _bop_files(tmp_path, pair)
    T = np.asarray(pair.ref.T_m2c, np.float64)
    decoy = {**entry, "obj_id": 9, "cam_t_m2c": [1.0, 2.0, 3.0]}
    forms = {"entry.json": entry, "list.json": [decoy, entry],
             "T.json": {"T_ref": T.tolist()}, "bare.json": T.tolist()}
    got = [cli.read_ref_pose(f["ref_pose"], obj_id=3, ref_im_id=1)]
    for name, obj in forms.items():
        (tmp_path / name).write_text(json.dumps(obj))
        got.append(cli.read_ref_pose(tmp_path / name, obj_id=3))
    for g in got:                       # mm -> metres, R row-major
        np.testing.assert_allclose(g, T, atol=1e-6)
        assert g.dtype == np.float32 and g.shape == (4, 4)
    whole = cli.read_camera(f["camera"], im_id=5, ref_im_id=1)
    np.testing.assert_allclose(whole["K_query"], pair.query.K, rtol=1e-6)
    np.testing.assert_allclose(whole["K_ref"], pair.ref.K, rtol=1e-6)
    assert whole["T_ref"] is None
    assert whole["depth_scale_query"] == pytest.approx(1e-4)    # 0.1 mm per unit
    (tmp_path / "one.json").write_text(json.dumps(cams["5"]))
    (tmp_path / "ref_one.json").write_text(json.dumps(cams["1"]))
    one = cli.read_camera(tmp_path / "one.json", ref_camera=tmp_path / "ref_one.json")
    np.testing.assert_allclose(one["K_ref"], pair.ref.K, rtol=1e-6)
    same = cli.read_camera(tmp_path / "one.json")                # the reference's too
    np.testing.assert_array_equal(same["K_ref"], same["K_query"])


def _write(d, name, obj):
    p = d / name
    p.write_text(obj if isinstance(obj, str) else json.dumps(obj))
    return p


@pytest.mark.parametrize("reader, content, kw, msg", [
    ("camera", {"1": {"cam_K": [1] * 9}}, {}, r"a whole scene_camera\.json \(1 images.*pass --im-id"),
    ("camera", {"1": {"cam_K": [500, 0, 40, 0, 500, 30, 0, 0, 1]}}, {"im_id": 7},
     r"--im-id 7: no such image, expected one of \[1\]"),
    ("camera", {"cam_K": [500, 0, 40, 0, 500, 30, 0, 0]}, {},
     r"field cam_K: has 8 numbers, expected 9"),
    ("camera", {"cam_K": [500, 0, 40, 0, -5, 30, 0, 0, 1]}, {}, r"field cam_K: got fy"),
    ("camera", {"cam_K": [500, 0, 40, 0, 500, 30, 0, 0, 1], "depth_scale": -1}, {},
     r"field depth_scale: got -1, expected a positive"),
    ("camera", {"fx": 500}, {}, r"got an object with fields fx, expected our pair file"),
    ("camera", "[1, 2]", {}, r"got list, expected our pair file"),
    ("camera", "{not json", {}, r"invalid JSON"),
    ("pose", {"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1]}, {}, r"missing field 'cam_t_m2c'"),
    ("pose", {"cam_R_m2c": [2, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 1]}, {},
     r"cam_R_m2c/cam_t_m2c: got a rotation block that is not orthonormal"),
    ("pose", [{"obj_id": 1, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 1]},
              {"obj_id": 2, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 1]}],
     {}, r"2 objects \(obj_id \[1, 2\]\); pass --obj-id"),
    ("pose", [{"obj_id": 1, "cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [0, 0, 1]}],
     {"obj_id": 4}, r"--obj-id 4: not there, expected one of obj_id \[1\]"),
    ("pose", {"3": []}, {"obj_id": 1}, r"whole scene_gt\.json .*pass --ref-im-id"),
    ("pose", {"T_ref": [[1, 0, 0], [0, 1, 0]]}, {}, r"field T_ref: has 6 numbers"),
    ("pose", "7", {}, r"got a JSON int, expected a scene_gt entry"),
])
def test_camera_and_ref_pose_errors_name_flag_file_and_field(tmp_path, reader, content, kw, msg):
    p = _write(tmp_path, "x.json", content)
    flag = "--camera" if reader == "camera" else "--ref-pose"
    fn = cli.read_camera if reader == "camera" else cli.read_ref_pose
    with pytest.raises(ValueError, match=re.escape(f"{flag} {p}") + r".*" + msg):
        fn(p, **kw)
    with pytest.raises(FileNotFoundError, match=re.escape(f"{flag} {tmp_path / 'nope.json'}")):
        fn(tmp_path / "nope.json")


def test_pose_bop_inputs_json_csv_and_viz(tmp_path, monkeypatch, capsys):
    """BOP camera + scene_gt in, a list with a valid and an invalid pair of one image: the
    JSON in metres and BOP units, the CSV rows as BOP reads them, the figures."""
    from singref6d_jax import viz
    from singref6d_jax.evaluate import read_bop_csv

    monkeypatch.setattr(cli, "_enable_compilation_cache", lambda: None)
    figs = []
    real = viz.pose_figure
    monkeypatch.setattr(viz, "pose_figure", lambda *a, **k: figs.append(real(*a, **k)) or figs[-1])
    pair = make_pair("box", angle_deg=25, hw=(240, 320), distance=0.3, seed=0)
    f, entry, _ = _bop_files(tmp_path, pair)
    empty = tmp_path / "empty.png"
    cv2.imwrite(str(empty), np.zeros((240, 320), np.uint8))
    good = {k: f[k] for k in ("query", "ref", "query_mask", "ref_mask", "query_depth",
                              "ref_depth")}
    bad = {**good, "query_mask": str(empty), "obj_id": 4}
    lst = _write(tmp_path, "pairs.json", [good, bad])
    rc = cli.main(["pose", "--list", str(lst), "--camera", f["camera"], "--ref-pose",
                   f["ref_pose"], "--scene-id", "2", "--im-id", "5", "--ref-im-id", "1",
                   "--obj-id", "3", "--out", str(tmp_path / "out.json"), "--out-csv",
                   str(tmp_path / "r.csv"), "--viz", str(tmp_path / "viz.png")])
    out = capsys.readouterr()
    assert rc == 0, out.err
    ok, no = json.loads((tmp_path / "out.json").read_text())
    # the BOP depth_scale (0.1 mm per unit) was applied: a 10x wrong scale cannot give this
    T = np.asarray(ok["T_query"], np.float64)
    assert ok["valid"] and ok["status"] == "ok"
    assert np.rad2deg(float(rotation_error(T.astype(np.float32), pair.query.T_m2c))) < 2.0
    assert np.linalg.norm(T[:3, 3] - pair.query.T_m2c[:3, 3]) < 0.01
    assert ok["R"] == pytest.approx(T[:3, :3].reshape(-1).tolist())
    assert ok["t"] == pytest.approx((T[:3, 3] * 1000).tolist())
    assert 0.3 * 1000 * 0.5 < np.linalg.norm(ok["t"]) < 0.3 * 1000 * 2     # mm, not m
    assert ok["score"] == ok["confidence"] > 0
    assert (ok["scene_id"], ok["im_id"], ok["obj_id"]) == (2, 5, 3)
    assert set(ok["timings"]) == {"read_s", "infer_s"} and ok["timings"]["infer_s"] > 0
    assert no["valid"] is False and no["status"] == "empty_mask" and no["obj_id"] == 4
    assert no["R"] is None and no["t"] is None and no["score"] == 0.0
    rows = read_bop_csv(str(tmp_path / "r.csv"))
    assert len(rows) == 1                                       # valid estimates only
    r = rows[0]
    assert (r["scene_id"], r["im_id"], r["obj_id"]) == (2, 5, 3)
    np.testing.assert_allclose(r["R"], T[:3, :3], atol=1e-6)
    np.testing.assert_allclose(r["t"], T[:3, 3] * 1000, atol=1e-3)
    per_image = sum(x["timings"]["read_s"] + x["timings"]["infer_s"] for x in (ok, no))
    assert r["time"] == pytest.approx(per_image, abs=2e-6)     # both pairs are image 5
    assert r["score"] == pytest.approx(ok["score"])
    # figures: one per pair, matches coloured by inlier, masks, boxes; invalid drawn so
    assert [Path(x["viz"]).name for x in (ok, no)] == ["viz_000.png", "viz_001.png"]
    assert all(Path(x["viz"]).read_bytes()[:4] == b"\x89PNG" for x in (ok, no))
    for fig, rec in zip(figs, (ok, no)):
        axes = {a.get_title().split(":")[0].split(",")[0]: a for a in fig.axes if a.get_title()}
        q, ref = axes["query"], axes["reference"]
        assert [im.get_gid() for im in q.images].count("mask") == 1
        assert [im.get_gid() for im in ref.images].count("mask") == 1
        assert len(ref.lines) == 12                            # the box at T_ref
        if rec["valid"]:
            assert len(q.lines) == 12 and "invalid" not in q.get_title()
            match_ax = [a for a in fig.axes if "matches" in a.get_title()][0]
            colours = {tuple(np.round(matplotlib_rgb(ln.get_color()), 2)) for ln in match_ax.lines}
            assert (0.6, 0.6, 0.6) in colours and (0.0, 1.0, 0.0) in colours
        else:
            assert len(q.lines) == 0 and q.get_title() == "query: pose invalid (empty_mask)"
            assert "invalid (empty_mask)" in fig._suptitle.get_text()
            assert not _ERROR_NUMBER.search(fig._suptitle.get_text())


def matplotlib_rgb(c):
    import matplotlib.colors

    return matplotlib.colors.to_rgb(c)


def test_pose_flag_errors(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cli, "_enable_compilation_cache", lambda: None)
    pair = make_pair("box", angle_deg=25, hw=(60, 80), distance=0.3, seed=0)
    f, _, _ = _bop_files(tmp_path, pair)
    base = ["pose", "--query", f["query"], "--ref", f["ref"], "--query-mask", f["query_mask"],
            "--ref-mask", f["ref_mask"], "--query-depth", f["query_depth"], "--ref-depth",
            f["ref_depth"], "--camera", f["camera"], "--im-id", "5", "--ref-im-id", "1",
            "--out", str(tmp_path / "never.json")]
    cases = [
        ([], r"--ref-pose: missing; --camera .*scene_camera\.json holds no T_ref"),
        (["--ref-pose", f["ref_pose"]], r"--ref-pose .*scene_gt\.json \(image 1\): 2 objects"),
        (["--ref-pose", f["ref_pose"], "--obj-id", "3", "--depth-scale", "0.001"],
         r"--depth-scale: got 0.001 m per unit, but --camera .* depth_scale 0.1 mm"),
        (["--ref-pose", f["ref_pose"], "--obj-id", "3", "--models-info",
          str(_write(tmp_path, "mi.json", {"1": {"diameter": 10}}))],
         r"--models-info .*mi\.json: --obj-id 3: not there"),
        (["--ref-pose", f["ref_pose"], "--obj-id", "3", "--sift-affine-tilt", "-1"],
         r"--sift-affine-tilt: got -1, expected 0 \(plain SIFT\) or >= 1"),
        (["--ref-pose", f["ref_pose"], "--obj-id", "3", "--sift-affine-tilt", "4",
          "--loftr-weights", "loftr-outdoor"],
         r"--sift-affine-tilt: got 4 with --loftr-weights, expected it only with SIFT"),
    ]
    for extra, msg in cases:
        assert cli.main(base + extra) == 2
        err = capsys.readouterr().err
        assert re.search(msg, err), (msg, err)
    assert not (tmp_path / "never.json").exists()
    lst = _write(tmp_path, "l.json", [{"query": "a.png", "camerra": "c.json"}])
    assert cli.main(["pose", "--list", str(lst)]) == 2
    assert "entry 0: unknown field(s) ['camerra']" in capsys.readouterr().err


def test_weight_path_errors_through_the_cli(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(cli, "_enable_compilation_cache", lambda: None)
    img = tmp_path / "i.png"
    cv2.imwrite(str(img), np.zeros((16, 16, 3), np.uint8))
    (tmp_path / "run").mkdir()
    (tmp_path / "w.txt").write_text("x")
    cases = [
        (["--depth-weights", str(tmp_path / "dav2.pth")],
         f"depth_weights: file not found: {tmp_path / 'dav2.pth'}"),
        (["--depth-weights", str(tmp_path / "w.txt")],
         f"depth_weights: got {tmp_path / 'w.txt'}, expected a converted .npz or an official"),
        (["--depth-weights", "dav2-vits", "--scaler-ckpt", str(tmp_path / "run")],
         f"scaler_ckpt: directory {tmp_path / 'run'} holds no scaler.npz"),
    ]
    # the scaler path is checked before any depth weights are fetched or converted
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("SINGREF6D_CACHE", str(tmp_path / "cache"))
    for extra, msg in cases:
        assert cli.main(["depth", str(img), *extra]) == 2
        err = capsys.readouterr().err
        assert msg in err and ".pth.npz" not in err and "dav2.npz" not in err, err


def test_pose_pipeline_takes_the_sift_affine_tilt():
    from singref6d_jax.cli.common import _pipeline

    args = SimpleNamespace(depth_weights=None, scaler_ckpt=None, loftr_weights=None,
                           pointdsc_weights=None, registration=None, depth_prior=False,
                           precision="float32", depth_error=None, sift_affine_tilt=4)
    params, config = _pipeline(args)
    assert config.matcher == "sift" and config.sift.affine_tilt == 4
    assert config.sift.num_slots == pipeline.PipelineConfig(depth="oracle", matcher="sift").sift.num_slots
    args.sift_affine_tilt = None
    assert _pipeline(args)[1].sift.affine_tilt == 0
