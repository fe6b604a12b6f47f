import contextlib
import io
import json
import re
import runpy
from pathlib import Path

import numpy as np
import pytest

from singref6d_jax import demo as demo_mod
from singref6d_jax import viz
from singref6d_jax.status import NO_CONSENSUS, STATUS_NAMES
from testing.configs import small_pose_stage
from testing.reuse import reusing

ROOT = Path(__file__).resolve().parents[1]
# the trained PointDSC checkpoint (benchmarks/RESULTS.md, PointDSC), with its .json sidecar
POINTDSC = ROOT / "benchmarks" / "checkpoints" / "pointdsc_synthetic.npz"


@pytest.fixture(scope="module")
def pipeline_infer():
    """The pipeline's ``infer``, each distinct input run once for this module
    (``testing.reuse``): the demo calls it twice on its pair (the second call timed), and
    both demo runs here have the same pair."""
    return reusing(demo_mod.infer)


def _demo_run(out, infer, argv=None):
    """One demo run with ``infer`` in place of the pipeline's: ``scripts/demo.py``'s
    ``main(argv)``, else ``run_demo(out)``. Returns ``(out, run_demo's return value (None
    from the script's main), result.json, stdout, the figures drawn)``.

    In this process, at the demo's default frame size: every run shares the compiled
    encoding and pose programs (the Quickstart's command line in a fresh interpreter is
    checked on fresh clones)."""
    figs, real = [], viz.pose_figure
    text = io.StringIO()
    with pytest.MonkeyPatch.context() as mp, contextlib.redirect_stdout(text):
        mp.setattr(viz, "pose_figure", lambda *a, **k: figs.append(real(*a, **k)) or figs[-1])
        mp.setattr(demo_mod, "infer", infer)
        if argv is None:
            res = demo_mod.run_demo(out)
        else:
            res = runpy.run_path(str(ROOT / "scripts" / "demo.py"))["main"](argv)
    return out, res, json.loads((out / "result.json").read_text()), text.getvalue(), figs


@pytest.fixture(scope="module")
def default_run(tmp_path_factory, pipeline_infer):
    """The demo script with its defaults (but ``--out``)."""
    out = tmp_path_factory.mktemp("demo")
    return _demo_run(out, pipeline_infer, ["--out", str(out)])


@pytest.fixture(scope="module")
def invalid_run(tmp_path_factory, pipeline_infer):
    """The demo on the real pipeline, with its answer turned into a failure (as RANSAC
    without consensus)."""
    real = pipeline_infer

    def failing(params, batch, config):
        out = dict(real(params, batch, config))
        B = np.asarray(out["valid"]).shape[0]
        out.update(valid=np.zeros(B, bool), status=np.full(B, NO_CONSENSUS, np.int32),
                   confidence=np.zeros(B, np.float32), T_query=np.asarray(batch["T_ref"]),
                   num_inliers=np.zeros(B, np.int32),
                   inliers=np.zeros(np.asarray(out["inliers"]).shape, bool))
        return out

    out = tmp_path_factory.mktemp("demo_invalid")
    return _demo_run(out, failing)


def test_demo_recovers_default_pose(default_run):
    out, _, res, stdout, _ = default_run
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
    assert "rotation error" in stdout and "status ok" in stdout
    assert res["registration"] == "ransac" and res["pointdsc_weights"] is None
    assert "registration: RANSAC," in stdout


def test_demo_invalid_pose_says_why_and_prints_no_errors(invalid_run):
    out, res, saved, text, _ = invalid_run
    assert res["valid"] is False and res["status"] == "no_consensus" == STATUS_NAMES[NO_CONSENSUS]
    assert res["confidence"] == 0.0
    assert res["rotation_error_deg"] is None and res["translation_error_m"] is None
    assert res["T_query_est"] is None
    assert saved["status"] == "no_consensus" and saved["rotation_error_deg"] is None
    assert "FAILED: no_consensus" in text and demo_mod.STATUS_WHY["no_consensus"] in text
    assert "rotation error" not in text and "translation error" not in text
    assert not re.search(r"\d\s*(deg|mm)\b", text.replace("deg about", "")), text
    assert (out / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_status_why_covers_every_failure_code():
    assert set(demo_mod.STATUS_WHY) == set(STATUS_NAMES[1:])


def _depth_axes(fig):
    return [a for a in fig.axes if "depth" in a.get_title()][0]


def test_demo_figure_depth_panel_is_the_labelled_crop_coloured_over_the_object(default_run):
    from singref6d_jax.data.synthetic import make_pair

    _, _, res, _, figs = default_run                           # the script's figure
    assert res["valid"] and len(figs) == 1
    fig = figs[0]
    ax = _depth_axes(fig)
    assert "256x256 ROI crop" in ax.get_title() and "oracle" in ax.get_title()
    im = ax.images[0]
    assert im.get_array().shape == (256, 256)                  # the crop, not pasted back
    # colour range within the object's own depth (the renderer's, read independently)
    pair = make_pair("box", axis="z", angle_deg=30.0, hw=(480, 640), seed=0)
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


def test_demo_figure_of_an_invalid_pose_is_titled_invalid(invalid_run):
    fig = invalid_run[4][0]
    sup = fig._suptitle.get_text()
    assert "pose invalid (no_consensus)" in sup
    assert not re.search(r"err|\d\s*mm\b", sup), sup
    q = [a for a in fig.axes if a.get_title().startswith("query: ")][0]
    assert q.get_title() == "query: pose invalid (no_consensus)"
    assert len(q.lines) == 12                                   # ground truth only
    assert q.get_legend_handles_labels()[1] == ["ground truth"]
    assert any(t.get_text().startswith("invalid: no_consensus") for t in q.texts)


# ------------------------------------------------------------ --registration / --pointdsc-weights

def _options(parser, dests=("registration", "pointdsc_weights")):
    return {a.dest: (a.option_strings, a.choices, a.default, a.metavar, a.help)
            for a in parser._actions if a.dest in dests}


def test_demo_registration_options_parse_as_pose_s():
    import argparse

    from singref6d_jax import cli

    subs = cli._subparsers(cli.build_parser())
    demo_opts = _options(subs["demo"])
    assert set(demo_opts) == {"registration", "pointdsc_weights"}
    assert demo_opts == _options(subs["pose"])              # the same options, the same help
    ap = demo_mod.add_demo_args(argparse.ArgumentParser())  # scripts/demo.py's parser
    assert _options(ap) == demo_opts
    args = ap.parse_args([])
    assert (args.registration, args.pointdsc_weights) == (None, None)
    args = ap.parse_args(["--registration", "pointdsc", "--pointdsc-weights", "w.npz"])
    assert (args.registration, args.pointdsc_weights) == ("pointdsc", "w.npz")
    with pytest.raises(SystemExit), contextlib.redirect_stderr(io.StringIO()):
        ap.parse_args(["--registration", "icp"])


def test_demo_registration_errors_before_anything_runs(tmp_path, capsys):
    from singref6d_jax import cli

    out = tmp_path / "demo"
    assert cli.main(["demo", "--registration", "pointdsc", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "singref6d demo: error: --registration pointdsc: needs --pointdsc-weights" in err
    assert cli.main(["demo", "--registration", "ransac", "--pointdsc-weights", str(POINTDSC),
                     "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert ("singref6d demo: error: --pointdsc-weights: given with --registration ransac, "
            "expected --registration pointdsc") in err
    main = runpy.run_path(str(ROOT / "scripts" / "demo.py"))["main"]
    with pytest.raises(ValueError, match="--registration pointdsc: needs --pointdsc-weights"):
        main(["--registration", "pointdsc", "--out", str(out)])
    assert not out.exists()                                  # nothing rendered or written


def test_demo_with_pointdsc_weights(tmp_path, pipeline_infer):
    """``scripts/demo.py --pointdsc-weights`` (implying ``--registration pointdsc``) with the
    trained checkpoint, end to end on small images: the demo's loader reads the weights and
    its pipeline registers with PointDSC, run here on 64 x 64 crops with ``FAST_VERIFY``
    (:func:`testing.configs.small_pose_stage`: none of the ``pose-256`` programs)."""
    seen = []

    def small(params, batch, config):
        seen.append((config, params))
        return pipeline_infer(params, batch, small_pose_stage(config))

    out, res, saved, stdout, figs = _demo_run(tmp_path, small, [
        "--out", str(tmp_path), "--size", "96", "128", "--pointdsc-weights", str(POINTDSC)])
    assert seen and all(c.registration == "pointdsc" and c.pointdsc is not None
                        and set(p) == {"pointdsc"} for c, p in seen)
    assert saved["registration"] == "pointdsc" and saved["pointdsc_weights"] == str(POINTDSC)
    assert saved["matcher"] == "SIFT" and saved["depth"].startswith("oracle")
    assert f"registration: PointDSC (weights {POINTDSC})" in stdout
    assert saved["valid"] is True and saved["status"] == "ok"
    assert saved["rotation_error_deg"] < 10.0 and saved["translation_error_m"] < 0.02
    assert np.all(np.isfinite(np.asarray(saved["T_query_est"])))
    assert len(figs) == 1 and (out / "demo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_demo_script_reports_bad_options_without_a_traceback(tmp_path, monkeypatch, capsys):
    """``scripts/demo.py`` run as a program: weights with ``--registration ransac`` exit 2
    with the message on stderr (as ``singref6d demo`` does); nothing is rendered."""
    from testing.scripts import run_as_program

    out = tmp_path / "demo"
    assert run_as_program("demo.py", ["--registration", "ransac", "--pointdsc-weights",
                                      POINTDSC, "--out", out], monkeypatch) == 2
    err = capsys.readouterr().err
    assert err.startswith("demo.py: error: --pointdsc-weights: given with --registration "
                          "ransac") and "Traceback" not in err
    assert not out.exists()
