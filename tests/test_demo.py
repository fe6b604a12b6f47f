import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np

from singref6d_jax import demo as demo_mod
from singref6d_jax.status import NO_CONSENSUS, STATUS_NAMES

ROOT = Path(__file__).resolve().parents[1]


def test_demo_recovers_default_pose(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "demo.py"), "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "result.json").read_text())
    for k in ("rotation_error_deg", "translation_error_m", "num_matches", "num_inliers",
              "seconds", "status", "confidence"):
        assert k in res
    assert res["valid"] is True and res["status"] == "ok"
    assert 0.0 < res["confidence"] <= 1.0
    assert res["rotation_error_deg"] < 2.0
    assert res["translation_error_m"] < 0.01
    assert res["num_inliers"] >= 3 and res["num_matches"] >= res["num_inliers"]
    png = (out / "demo.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert "rotation error" in r.stdout and "status ok" in r.stdout


def test_demo_invalid_pose_says_why_and_prints_no_errors(tmp_path, monkeypatch, capsys):
    # the real pipeline, with its answer turned into a failure (as RANSAC without consensus)
    real = demo_mod.infer

    def failing(params, batch, config):
        out = dict(real(params, batch, config))
        B = np.asarray(out["valid"]).shape[0]
        out.update(valid=np.zeros(B, bool), status=np.full(B, NO_CONSENSUS, np.int32),
                   confidence=np.zeros(B, np.float32), T_query=np.asarray(batch["T_ref"]),
                   num_inliers=np.zeros(B, np.int32),
                   inliers=np.zeros(np.asarray(out["inliers"]).shape, bool))
        return out

    monkeypatch.setattr(demo_mod, "infer", failing)
    out = tmp_path / "demo"
    res = demo_mod.run_demo(out, size=(120, 160))
    text = capsys.readouterr().out
    assert res["valid"] is False and res["status"] == "no_consensus" == STATUS_NAMES[NO_CONSENSUS]
    assert res["confidence"] == 0.0
    assert res["rotation_error_deg"] is None and res["translation_error_m"] is None
    assert res["T_query_est"] is None
    saved = json.loads((out / "result.json").read_text())
    assert saved["status"] == "no_consensus" and saved["rotation_error_deg"] is None
    assert "FAILED: no_consensus" in text and demo_mod.STATUS_WHY["no_consensus"] in text
    assert "rotation error" not in text and "translation error" not in text
    assert not re.search(r"\d\s*(deg|mm)\b", text.replace("deg about", "")), text
    assert (out / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_status_why_covers_every_failure_code():
    assert set(demo_mod.STATUS_WHY) == set(STATUS_NAMES[1:])


def _capture_figures(monkeypatch):
    from singref6d_jax import viz

    figs, real = [], viz.pose_figure
    monkeypatch.setattr(viz, "pose_figure", lambda *a, **k: figs.append(real(*a, **k)) or figs[-1])
    return figs


def _depth_axes(fig):
    return [a for a in fig.axes if "depth" in a.get_title()][0]


def test_demo_figure_depth_panel_is_the_labelled_crop_coloured_over_the_object(
        tmp_path, monkeypatch):
    from singref6d_jax.data.synthetic import make_pair

    figs = _capture_figures(monkeypatch)
    # a small frame, the demo's default pose stage: the pose program is the one of the
    # subprocess demo above and of the CLI's single pairs (crops are 256x256 whatever the
    # frame), compiled once for the whole run through the session's compilation cache
    res = demo_mod.run_demo(tmp_path / "demo", size=(120, 160), verbose=False)
    assert res["valid"] and len(figs) == 1
    fig = figs[0]
    ax = _depth_axes(fig)
    assert "256x256 ROI crop" in ax.get_title() and "oracle" in ax.get_title()
    im = ax.images[0]
    assert im.get_array().shape == (256, 256)                  # the crop, not pasted back
    # colour range within the object's own depth (the renderer's, read independently)
    pair = make_pair("box", axis="z", angle_deg=30.0, hw=(120, 160), seed=0)
    obj = pair.query.depth[pair.query.mask & (pair.query.depth > 0)]
    lo, hi = im.get_clim()
    assert obj.min() - 1e-6 <= lo < hi <= obj.max() + 1e-6
    frac_shown = 1.0 - np.mean(np.ma.getmaskarray(im.get_array()))
    assert 0.05 < frac_shown < 0.95                            # background is not coloured
    assert tuple(im.cmap.get_bad()[:3]) == (0.5, 0.5, 0.5)
    q = [a for a in fig.axes if a.get_title().startswith("query: ")][0]
    assert "projected 3-D boxes" in q.get_title() and len(q.lines) == 24
    ref = [a for a in fig.axes if a.get_title() == "reference"][0]
    assert len(ref.lines) == 12 and [im.get_gid() for im in ref.images].count("mask") == 1
    assert "rot err" in fig._suptitle.get_text()


def test_demo_figure_of_an_invalid_pose_is_titled_invalid(tmp_path, monkeypatch):
    real = demo_mod.infer

    def failing(params, batch, config):
        out = dict(real(params, batch, config))
        B = np.asarray(out["valid"]).shape[0]
        out.update(valid=np.zeros(B, bool), status=np.full(B, NO_CONSENSUS, np.int32),
                   confidence=np.zeros(B, np.float32), T_query=np.asarray(batch["T_ref"]))
        return out

    monkeypatch.setattr(demo_mod, "infer", failing)
    figs = _capture_figures(monkeypatch)
    demo_mod.run_demo(tmp_path / "demo", size=(120, 160), verbose=False)
    fig = figs[0]
    sup = fig._suptitle.get_text()
    assert "pose invalid (no_consensus)" in sup
    assert not re.search(r"err|\d\s*mm\b", sup), sup
    q = [a for a in fig.axes if a.get_title().startswith("query: ")][0]
    assert q.get_title() == "query: pose invalid (no_consensus)"
    assert len(q.lines) == 12                                   # ground truth only
    assert q.get_legend_handles_labels()[1] == ["ground truth"]
    assert any(t.get_text().startswith("invalid: no_consensus") for t in q.texts)
