"""singref6d_jax.weights: named checkpoints fetched from a loopback stand-in for the hub
(127.0.0.1, ``HF_ENDPOINT`` pointed at it), converted into a temporary cache, loaded."""

import hashlib
import http.server
import io
import os
import threading
import urllib.parse
import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")
hub_constants = pytest.importorskip("huggingface_hub.constants")

from singref6d_jax import weights as W  # noqa: E402
from singref6d_jax.convert import depth as cd  # noqa: E402
from singref6d_jax.models import depth_anything as dav2  # noqa: E402
from singref6d_jax.params import load_params  # noqa: E402

REPO = "test-owner/tiny-dav2"
FILE = "tiny_dav2_metric_hypersim.pth"
COMMIT = "0123456789abcdef0123456789abcdef01234567"
NAME = "test-tiny-dav2"
OPTS = {"metric": True, "max_depth": 20.0, "num_heads": 2, "layer_idx": [0, 1, 2, 3]}


@pytest.fixture(scope="module")
def tiny_pth():
    """An official-layout tiny DAv2 state dict (seeded random weights), as .pth bytes."""
    from testing.references import official_dav2

    m = official_dav2(small=True, metric=True, seed=3)
    buf = io.BytesIO()
    torch.save(m.state_dict(), buf)
    return buf.getvalue()


class _Hub:
    """A bounded ThreadingHTTPServer answering ``/{repo}/resolve/{rev}/{file}`` (HEAD, GET)
    with the headers huggingface_hub reads: ``ETag`` (the LFS sha256), ``X-Repo-Commit``,
    ``Content-Length``. ``body`` overrides what GET sends (corruption tests)."""

    def __init__(self, files):
        self.files, self.body, self.gets = dict(files), {}, 0
        hub = self

        class H(http.server.BaseHTTPRequestHandler):
            def log_message(self, *a):
                pass

            def _answer(self, send_body):
                parts = urllib.parse.unquote(urllib.parse.urlsplit(self.path).path).strip("/").split("/")
                key = ("/".join(parts[:2]), "/".join(parts[4:])) if len(parts) > 4 else None
                if key is None or parts[2] != "resolve" or key not in hub.files:
                    self.send_response(404)
                    self.send_header("X-Error-Code", "EntryNotFound")
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
                data = hub.files[key]
                out = hub.body.get(key, data) if send_body else data
                self.send_response(200)
                self.send_header("ETag", '"' + hashlib.sha256(data).hexdigest() + '"')
                self.send_header("X-Repo-Commit", COMMIT)
                self.send_header("Content-Length", str(len(out)))
                self.end_headers()
                if send_body:
                    hub.gets += 1
                    self.wfile.write(out)

            def do_HEAD(self):
                self._answer(False)

            def do_GET(self):
                self._answer(True)

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), H)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        # a short poll interval: stop() returns within 50 ms instead of 0.5 s (per test)
        self.thread = threading.Thread(target=self.server.serve_forever, kwargs={"poll_interval": 0.05},
                                       daemon=True)
        self.thread.start()

    def stop(self):
        if self.thread.is_alive():
            self.server.shutdown()
            self.server.server_close()
            self.thread.join(timeout=10)


@pytest.fixture
def hub(tiny_pth, tmp_path, monkeypatch):
    h = _Hub({(REPO, FILE): tiny_pth})
    monkeypatch.setenv("HF_ENDPOINT", h.url)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    monkeypatch.delenv("HF_HUB_CACHE", raising=False)
    monkeypatch.delenv("HF_HUB_OFFLINE", raising=False)
    monkeypatch.setenv("SINGREF6D_CACHE", str(tmp_path / "converted"))
    # huggingface_hub reads these at import
    monkeypatch.setattr(hub_constants, "ENDPOINT", h.url)
    monkeypatch.setattr(hub_constants, "HUGGINGFACE_CO_URL_TEMPLATE",
                        h.url + "/{repo_id}/resolve/{revision}/{filename}")
    monkeypatch.setattr(hub_constants, "HF_HUB_CACHE", str(tmp_path / "hf" / "hub"))
    monkeypatch.setattr(hub_constants, "HF_HUB_OFFLINE", False)
    monkeypatch.setitem(W.REGISTRY, NAME, W.Checkpoint(
        NAME, "depth", REPO, FILE, "main", "official .pth", "test", "tiny test model", OPTS))
    yield h
    h.stop()


def _offline(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(hub_constants, "HF_HUB_OFFLINE", True)


def _converted(tmp_path):
    return sorted((tmp_path / "converted").rglob("*.npz"))


def _depth(name_or_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # untrained scalers
        params, cfg = load_params(name_or_path)
    rgb = np.random.default_rng(0).integers(0, 255, (1, 42, 56, 3), dtype=np.uint8)
    return params, np.asarray(dav2.predict_depth(params["depth"], cfg.depth_model.depth, rgb,
                                                 input_size=42))


def test_fetch_by_name_loads_like_direct_conversion_then_cache_and_offline(
        hub, tiny_pth, tmp_path, monkeypatch, conversions, capsys):
    path = W.fetch(NAME)
    assert path.exists() and path.with_suffix(".json").exists()
    assert path.parent.name == hashlib.sha256(tiny_pth).hexdigest()
    assert conversions and "converting" in capsys.readouterr().err
    # the same as converting the file by hand
    src = tmp_path / FILE
    src.write_bytes(tiny_pth)
    direct, _, _ = cd.convert_file(src, tmp_path / "direct.npz", **OPTS)
    p_name, d_name = _depth(NAME)
    p_direct, d_direct = _depth(direct)
    np.testing.assert_array_equal(d_name, d_direct)
    assert np.isfinite(d_name).all() and d_name.shape == (1, 42, 56)
    # second call with the server gone: the cache, no conversion, no download
    gets = hub.gets
    hub.stop()
    n = len(conversions)
    assert W.fetch(NAME) == path and len(conversions) == n
    # offline: from the cache as well
    _offline(monkeypatch)
    assert W.resolve_weights(NAME, "depth") == path and len(conversions) == n
    assert hub.gets == gets == 1


def test_offline_with_nothing_cached_names_the_fetch_command(hub, monkeypatch):
    _offline(monkeypatch)
    with pytest.raises(W.WeightsNotCachedError, match=f"singref6d weights fetch {NAME}"):
        load_params(NAME)
    assert hub.gets == 0


@pytest.mark.parametrize("how", ["wrong bytes", "truncated"])
def test_corrupted_download_leaves_nothing_usable(hub, tiny_pth, tmp_path, monkeypatch,
                                                  conversions, how):
    bad = bytearray(tiny_pth)
    if how == "wrong bytes":
        bad[len(bad) // 2] ^= 0xFF
        err = ValueError
    else:
        bad = bad[: len(bad) // 2]
        err = OSError
    hub.body[(REPO, FILE)] = bytes(bad)
    with pytest.raises(err, match="corrupted|size"):
        W.fetch(NAME)
    assert conversions == [] and _converted(tmp_path) == []
    # nothing a later offline run could pick up
    _offline(monkeypatch)
    with pytest.raises(W.WeightsNotCachedError):
        W.fetch(NAME)
    # once the hub serves the right bytes again, it works
    monkeypatch.delenv("HF_HUB_OFFLINE")
    monkeypatch.setattr(hub_constants, "HF_HUB_OFFLINE", False)
    hub.body.clear()
    assert W.fetch(NAME).exists() and len(_converted(tmp_path)) == 1


def test_hf_uri(hub, tiny_pth, tmp_path, monkeypatch, conversions):
    # hf:// carries no registry options: a tiny non-standard encoder needs them -> clear error
    with pytest.raises(ValueError, match="num_heads"):
        W.resolve_weights(f"hf://{REPO}/{FILE}@main", "depth")
    assert _converted(tmp_path) == []
    with pytest.raises(ValueError, match="hf://owner/repo"):
        W.resolve_weights("hf://just-a-repo", "depth")


def test_official_file_converts_once(tiny_pth, tmp_path, monkeypatch, conversions, capsys):
    monkeypatch.setenv("SINGREF6D_CACHE", str(tmp_path / "converted"))
    from testing.references import kornia_loftr

    src = tmp_path / "loftr_outdoor.ckpt"
    torch.save({"state_dict": {"matcher." + k: v for k, v in kornia_loftr(seed=1).state_dict().items()}},
               src)
    a = W.resolve_weights(src, "loftr")
    assert "converting" in capsys.readouterr().err and len(conversions) == 1
    mtime = a.stat().st_mtime_ns
    params, cfg = load_params(loftr_weights=src)                 # through load_params
    assert cfg.matcher == "loftr" and cfg.loftr.temp_bug_fix is False
    assert W.resolve_weights(src, "loftr") == a and len(conversions) == 1
    assert a.stat().st_mtime_ns == mtime and capsys.readouterr().err == ""
    # the CLI: convert to an explicit --out (the old convert_weights.py job), and list
    from singref6d_jax.cli import main

    out = tmp_path / "cli" / "l.npz"
    assert main(["weights", "convert", str(src), "--out", str(out)]) == 0
    assert out.exists() and out.with_suffix(".json").exists()
    assert main(["weights", "list"]) == 0
    listed = capsys.readouterr().out
    assert "dav2-metric-hypersim-vits" in listed and "kornia/loftr" in listed


def test_cli_fetch_prints_the_path(hub, capsys):
    from singref6d_jax.cli import main

    assert main(["weights", "fetch", NAME]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith(NAME + ": ") and line.endswith(".npz") and os.path.exists(line.split(": ")[1])
    assert main(["weights", "fetch", "no-such-model"]) == 2
    assert "dav2-vits" in capsys.readouterr().err
    # scripts/evaluate.py resolves names before loading
    from singref6d_jax import evaluate as ev
    from singref6d_jax.pipeline import PipelineConfig

    got = []
    ev.pipeline_from_args("learned", "sift", depth_weights=NAME,
                          load_params=lambda **kw: got.append(kw) or (
                              {}, PipelineConfig(depth="learned", matcher="sift",
                                                 depth_model="cfg")))
    assert got[0]["depth_weights"] == line.split(": ")[1]


def test_clear_errors(tmp_path):
    with pytest.raises(ValueError, match="dav2-metric-hypersim-vits.*loftr-outdoor|known"):
        W.resolve_weights("no-such-model", "depth")
    with pytest.raises(ValueError) as e:
        load_params("no-such-model")
    assert "dav2-vits" in str(e.value) and "depth_weights" in str(e.value)
    with pytest.raises(FileNotFoundError, match=r"depth_weights.*nope\.pth"):
        load_params(str(tmp_path / "nope.pth"))
    with pytest.raises(FileNotFoundError, match=r"loftr_weights.*nope\.npz"):
        load_params(loftr_weights=tmp_path / "nope.npz")
    with pytest.raises(ValueError, match="a loftr checkpoint, expected a depth one"):
        W.resolve_weights("loftr-outdoor", "depth")
    assert {"dav2-vits", "dav2-vitb", "dav2-vitl", "loftr-outdoor", "loftr-indoor",
            "loftr-indoor-ds-new"} <= set(W.REGISTRY)
    for enc in ("vits", "vitb", "vitl"):
        for ds, md in (("hypersim", 20.0), ("vkitti", 80.0)):
            c = W.REGISTRY[f"dav2-metric-{ds}-{enc}"]
            assert c.options == {"encoder": enc, "metric": True, "max_depth": md}
    assert [n for n, c in W.REGISTRY.items() if c.options.get("temp_bug_fix")] == ["loftr-indoor-ds-new"]


@pytest.mark.parametrize("name, kind", [("depth_anything_v2_vits.pth", "depth_weights"),
                                        ("outdoor_ds.ckpt", "loftr_weights"),
                                        ("model.safetensors", "depth_weights")])
def test_corrupt_official_file_is_a_clear_error_naming_it(tmp_path, name, kind):
    """Garbage bytes under an official file name: an error that names the file and says
    what was expected (not a raw UnpicklingError / safetensors error), nothing cached."""
    from singref6d_jax.checkpoint import CheckpointFileError
    from singref6d_jax.convert.common import read_torch_state_dict

    bad = tmp_path / name
    bad.write_bytes(b"\x80\x04garbage, not a checkpoint" * 37)
    with pytest.raises(CheckpointFileError) as e:
        read_torch_state_dict(bad)
    assert str(bad) in str(e.value) and "expected" in str(e.value)
    with pytest.raises(CheckpointFileError) as e:
        load_params(**{kind: str(bad)})
    assert str(bad) in str(e.value)
