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
    res = demo_mod.run_demo(out, size=(120, 160), hypotheses=64)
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
