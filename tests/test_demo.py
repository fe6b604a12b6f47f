import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_demo_recovers_default_pose(tmp_path):
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, str(ROOT / "scripts" / "demo.py"), "--out", str(out)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    res = json.loads((out / "result.json").read_text())
    for k in ("rotation_error_deg", "translation_error_m", "num_matches", "num_inliers", "seconds"):
        assert k in res
    assert res["valid"] is True
    assert res["rotation_error_deg"] < 2.0
    assert res["translation_error_m"] < 0.01
    assert res["num_inliers"] >= 3 and res["num_matches"] >= res["num_inliers"]
    png = (out / "demo.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    assert "rotation error" in r.stdout
