"""``--registration pointdsc --pointdsc-weights`` in the command lines (#30): the evaluation's
``pipeline_from_args`` (errors, loading through ``load_params``), ``singref6d pose`` on a
synthetic pair and ``scripts/evaluate.py --no-verify`` (PointDSC's pose alone), with a tiny
converted PointDSC checkpoint (random weights: what is tested is the plumbing, not the
poses). The pose stage runs on 64 x 64 crops with ``FAST_VERIFY`` (the CLI's loader wrapped,
the real one still reading the weights), so this file compiles none of the suite's
``pose-256`` programs."""

import json
from types import SimpleNamespace

import cv2
import jax
import numpy as np
import pytest

from singref6d_jax import cli, pipeline
from singref6d_jax import evaluate as ev
from singref6d_jax.data.synthetic import make_pair
from singref6d_jax.evaluate import cli as ev_cli
from singref6d_jax.models import pointdsc as P
from singref6d_jax.registration import resolve_registration
from testing.configs import small_pose_stage

TINY = P.PointDSCConfig(num_layers=2, num_channels=16, k=8)


@pytest.fixture(scope="module")
def tiny_npz(tmp_path_factory):
    path = tmp_path_factory.mktemp("pdsc") / "tiny.npz"
    P.save(path, P.init(jax.random.PRNGKey(0), TINY), TINY)
    return str(path)


def test_pipeline_from_args_pointdsc(tiny_npz, tmp_path):
    with pytest.raises(ValueError, match="pointdsc_weights: got None.*--pointdsc-weights"):
        ev.pipeline_from_args("oracle", "sift", registration="pointdsc")
    with pytest.raises(ValueError, match="pointdsc_weights.*does not exist"):
        ev.pipeline_from_args("oracle", "sift", registration="pointdsc",
                              pointdsc_weights=str(tmp_path / "nope.npz"))
    with pytest.raises(ValueError, match="pointdsc_weights.*registration='ransac'"):
        ev.pipeline_from_args("oracle", "sift", pointdsc_weights=tiny_npz)
    with pytest.raises(ValueError, match="registration: got 'icp'"):
        ev.pipeline_from_args("oracle", "sift", registration="icp")
    # oracle depth + SIFT + PointDSC: the weights are loaded (no "no weights" shortcut)
    cfg, params = ev.pipeline_from_args("oracle", "sift", registration="pointdsc",
                                        pointdsc_weights=tiny_npz)
    assert (cfg.depth, cfg.matcher, cfg.registration) == ("oracle", "sift", "pointdsc")
    assert cfg.pointdsc == TINY and set(params) == {"pointdsc"}
    # the command lines' one rule (pose, demo, evaluate), checked before any weights are read
    assert resolve_registration(None, None) == "ransac"
    assert resolve_registration(None, tiny_npz) == "pointdsc"
    assert resolve_registration("ransac", None) == "ransac"
    with pytest.raises(ValueError, match="--pointdsc-weights.*--registration ransac"):
        resolve_registration("ransac", tiny_npz)
    with pytest.raises(ValueError, match="--registration pointdsc: needs --pointdsc-weights"):
        resolve_registration("pointdsc", None)
    with pytest.raises(ValueError, match="--registration: got 'icp'"):
        resolve_registration("icp", None)
    from singref6d_jax.cli.common import _registration

    assert _registration(SimpleNamespace(registration=None, pointdsc_weights=tiny_npz)) \
        == "pointdsc"
    # scripts/evaluate.py applies the same rule: pointdsc without weights fails at parsing,
    # before any data or weights are touched
    with pytest.raises(ValueError, match="--registration pointdsc: needs --pointdsc-weights"):
        ev_cli.main(["--registration", "pointdsc", "--out", str(tmp_path / "never")])
    assert not (tmp_path / "never").exists()


def test_pose_command_with_pointdsc(tiny_npz, tmp_path, monkeypatch, capsys):
    pair = make_pair("box", angle_deg=20, hw=(96, 128), distance=0.3, seed=0)
    f = {}
    for side in ("query", "ref"):
        v = getattr(pair, side)
        f[side] = str(tmp_path / f"{side}.png")
        cv2.imwrite(f[side], v.rgb[..., ::-1])
        f[f"{side}_mask"] = str(tmp_path / f"{side}_mask.png")
        cv2.imwrite(f[f"{side}_mask"], v.mask.astype(np.uint8) * 255)
        f[f"{side}_depth"] = str(tmp_path / f"{side}_depth.png")
        cv2.imwrite(f[f"{side}_depth"], np.round(v.depth * 1000).astype(np.uint16))
    f["camera"] = str(tmp_path / "camera.json")
    (tmp_path / "camera.json").write_text(json.dumps(
        {"K_query": pair.query.K.tolist(), "K_ref": pair.ref.K.tolist(),
         "T_ref": pair.ref.T_m2c.tolist()}))
    real = cli._pipeline
    seen = []

    def small_pipeline(args):                     # the real loader, then small crops
        params, config = real(args)
        seen.append(config)
        return params, small_pose_stage(config)

    monkeypatch.setattr(cli, "_pipeline", small_pipeline)
    base = ["pose"] + [a for k in ("query", "ref", "query_mask", "ref_mask", "camera",
                                   "query_depth", "ref_depth")
                       for a in ("--" + k.replace("_", "-"), f[k])]
    out = tmp_path / "pose.json"
    capsys.readouterr()
    assert cli.main(base + ["--registration", "pointdsc", "--out", str(out)]) == 2
    assert "--pointdsc-weights" in capsys.readouterr().err and not seen
    assert cli.main(base + ["--registration", "pointdsc", "--pointdsc-weights",
                            str(tmp_path / "missing.npz"), "--out", str(out)]) == 2
    assert "pointdsc_weights: file not found" in capsys.readouterr().err
    rc = cli.main(base + ["--registration", "pointdsc", "--pointdsc-weights", tiny_npz,
                          "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    assert seen[-1].registration == "pointdsc" and seen[-1].pointdsc == TINY
    res = json.loads(out.read_text())
    assert res["registration"] == "pointdsc" and res["matcher"] == "sift"
    assert isinstance(res["status"], str) and isinstance(res["valid"], bool)
    T = np.asarray(res["T_query"])
    assert T.shape == (4, 4) and np.all(np.isfinite(T))
    help_text = cli._subparsers(cli.build_parser())["pose"].format_help()
    assert "--registration" in help_text and "--pointdsc-weights" in help_text


def test_evaluate_command_pointdsc_alone(tiny_npz, tmp_path, monkeypatch):
    real = ev_cli.pipeline_from_args
    calls = []

    def small(*a, **kw):                          # the real loader, then small crops
        calls.append(kw)
        cfg, params = real(*a, **kw)
        return small_pose_stage(cfg), params

    monkeypatch.setattr(ev_cli, "pipeline_from_args", small)
    seen, real_infer = [], pipeline.infer

    def infer(params, batch, config):
        seen.append(config)
        return real_infer(params, batch, config)

    monkeypatch.setattr(pipeline, "infer", infer)
    out = tmp_path / "eval"
    doc = ev.main(["--dataset", "synthetic", "--pairs", "2", "--seed", "5", "--size", "96",
                   "128", "--batch-size", "2", "--out", str(out), "--no-progress",
                   "--pointdsc-weights", tiny_npz, "--no-verify"])    # implies pointdsc
    assert calls[-1]["registration"] == "pointdsc"
    assert seen and all(c.registration == "pointdsc" and c.verify is None for c in seen)
    assert doc["counts"]["attempted"] == 2
    # the loop records the registration and the weights in the setting, written once
    weights = {"depth": None, "scaler": None, "loftr": None, "pointdsc": tiny_npz}
    assert doc["setting"]["registration"] == "pointdsc" and doc["setting"]["verify"] is False
    assert doc["setting"]["weights"] == weights
    assert not {"registration", "verify", "weights"} & set(doc)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["setting"] == doc["setting"]
    md = (out / "summary.md").read_text()
    assert md.startswith("# Evaluation: synthetic\n\nRegistration: PointDSC")
    assert "its pose alone (no dense verification)" in md and tiny_npz in md
    assert "Pairs attempted 2" in md
    with pytest.raises(ValueError, match="--pointdsc-weights"):
        ev.main(["--registration", "pointdsc", "--out", str(tmp_path / "x")])
    with pytest.raises(ValueError, match="--registration ransac"):
        ev.main(["--registration", "ransac", "--pointdsc-weights", tiny_npz,
                 "--out", str(tmp_path / "y")])
