"""singref6d_jax.weights, PointDSC (#30): the named releases fetched with pooch from a
loopback stand-in for GitHub (127.0.0.1, ``SINGREF6D_GITHUB_ENDPOINT`` pointed at it) serving
a tiny generated state dict and config.json under the official paths, converted into a
temporary cache; offline use, corrupt downloads, the CLI and local ``.pkl`` files."""

import dataclasses
import hashlib
import http.server
import io
import json
import socket
import threading
import urllib.parse

import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("pooch")

from singref6d_jax import download as D  # noqa: E402
from singref6d_jax import weights as W  # noqa: E402
from singref6d_jax.checkpoint import CheckpointFileError  # noqa: E402

NAME = "pointdsc-3dmatch"
RELEASE = "XuyangBai/PointDSC/master/snapshot/PointDSC_3DMatch_release"
PKL = f"{RELEASE}/models/model_best.pkl"
CFG = f"{RELEASE}/config.json"
ARCH = {"num_layers": 2, "num_channels": 32, "k": 10}
# the release's config.json, with the tiny architecture of the served weights
CONFIG = {"in_dim": 6, **ARCH, "num_iterations": 10, "ratio": 0.1, "inlier_threshold": 0.1,
          "sigma_d": 0.1, "descriptor": "fcgf", "lr": 1e-4}


def _state_dict_bytes(seed=0, **arch):
    from testing.references import official_pointdsc

    buf = io.BytesIO()
    torch.save(official_pointdsc(seed, **(arch or ARCH)).state_dict(), buf)
    return buf.getvalue()


@pytest.fixture(scope="module")
def tiny_pkl():
    return _state_dict_bytes()


class _GitHub:
    """A bounded ThreadingHTTPServer answering ``GET /{owner}/{repo}/{branch}/{path}`` from
    ``files``; ``body`` overrides what is sent (corruption tests), ``gets`` counts the
    bodies sent per path."""

    def __init__(self, files):
        self.files, self.body, self.gets = dict(files), {}, {}
        gh = self

        class H(http.server.BaseHTTPRequestHandler):
            def log_message(self, *a):
                pass

            def do_GET(self):
                key = urllib.parse.unquote(urllib.parse.urlsplit(self.path).path).strip("/")
                if key not in gh.files:
                    self.send_response(404)
                    self.send_header("Content-Length", "0")
                    self.end_headers()
                    return
                out = gh.body.get(key, gh.files[key])
                self.send_response(200)
                self.send_header("Content-Type", "application/octet-stream")
                self.send_header("Content-Length", str(len(out)))
                self.end_headers()
                gh.gets[key] = gh.gets.get(key, 0) + 1
                self.wfile.write(out)

        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), H)
        self.server.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever,
                                       kwargs={"poll_interval": 0.05}, daemon=True)
        self.thread.start()

    def stop(self):
        if self.thread.is_alive():
            self.server.shutdown()
            self.server.server_close()
            self.thread.join(timeout=10)


@pytest.fixture
def github(tiny_pkl, tmp_path, monkeypatch):
    gh = _GitHub({PKL: tiny_pkl, CFG: json.dumps(CONFIG).encode()})
    monkeypatch.setenv("SINGREF6D_GITHUB_ENDPOINT", gh.url)
    monkeypatch.setenv("SINGREF6D_CACHE", str(tmp_path / "cache"))
    for var in ("SINGREF6D_OFFLINE", "HF_HUB_OFFLINE", "HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY",
                "http_proxy", "https_proxy", "all_proxy"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("NO_PROXY", "127.0.0.1,localhost")
    monkeypatch.setattr(D, "RETRIES", 0)        # a failure is final (no 1 s back-off)
    yield gh
    gh.stop()


def _local(tmp_path, rel=PKL):
    return tmp_path / "cache" / "downloads" / "raw.githubusercontent.com" / rel


def _converted(tmp_path):
    return sorted((tmp_path / "cache").rglob("*.npz"))


def _with_sha(monkeypatch, sha):
    monkeypatch.setitem(W.REGISTRY, NAME, dataclasses.replace(W.REGISTRY[NAME], sha256=sha))


def test_fetch_downloads_once_converts_once_then_offline(github, tiny_pkl, tmp_path,
                                                         monkeypatch, conversions, capsys):
    path = W.fetch(NAME)
    assert path.exists() and path.with_suffix(".json").exists()
    assert path.parent.name == hashlib.sha256(tiny_pkl).hexdigest()
    assert github.gets == {PKL: 1, CFG: 1} and len(conversions) == 1
    assert "converting" in capsys.readouterr().err
    # the download cache: the official paths under the original host, no temporary file left
    assert _local(tmp_path).read_bytes() == tiny_pkl
    assert json.loads(_local(tmp_path, CFG).read_text()) == CONFIG
    left = sorted(p.name for p in (tmp_path / "cache" / "downloads").rglob("*") if p.is_file())
    assert left == ["config.json", "model_best.pkl"]
    # the release's settings are in the converted sidecar
    side = json.loads(path.with_suffix(".json").read_text())
    assert "0.1" in json.dumps(side) and "config.json" in json.dumps(side)
    # second call: no download, no conversion
    assert W.fetch(NAME) == path
    assert github.gets == {PKL: 1, CFG: 1} and len(conversions) == 1
    # offline (either switch) with the server gone: from the caches
    github.stop()
    for var in ("SINGREF6D_OFFLINE", "HF_HUB_OFFLINE"):
        with monkeypatch.context() as m:
            m.setenv(var, "1")
            assert W.resolve_weights(NAME, "pointdsc") == path
    assert len(conversions) == 1
    # a known, right sha256 is accepted (and checked on the cached file)
    _with_sha(monkeypatch, hashlib.sha256(tiny_pkl).hexdigest())
    monkeypatch.setenv("SINGREF6D_OFFLINE", "1")
    assert W.fetch(NAME) == path


def test_offline_or_unreachable_with_nothing_cached_names_the_fetch_command(github, tmp_path,
                                                                             monkeypatch):
    monkeypatch.setenv("SINGREF6D_OFFLINE", "1")
    with pytest.raises(W.WeightsNotCachedError, match=f"singref6d weights fetch {NAME}"):
        W.resolve_weights(NAME, "pointdsc")
    assert github.gets == {}
    monkeypatch.delenv("SINGREF6D_OFFLINE")
    # a port nothing listens on
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setenv("SINGREF6D_GITHUB_ENDPOINT", f"http://127.0.0.1:{port}")
    with pytest.raises(W.WeightsNotCachedError, match="singref6d weights fetch pointdsc-kitti"):
        W.fetch("pointdsc-kitti")
    # a server without the file: an HTTP error naming the URL
    monkeypatch.setenv("SINGREF6D_GITHUB_ENDPOINT", github.url)
    with pytest.raises(OSError, match="404.*PointDSC_KITTI_release/models/model_best.pkl|"
                                      "PointDSC_KITTI_release/models/model_best.pkl.*404"):
        W.fetch("pointdsc-kitti")
    assert _converted(tmp_path) == []
    assert not list((tmp_path / "cache" / "downloads").rglob("*.pkl"))


def test_wrong_sha256_removes_the_file_and_raises(github, tiny_pkl, tmp_path, monkeypatch,
                                                  conversions):
    _with_sha(monkeypatch, "0" * 64)
    with pytest.raises(ValueError, match="corrupted download"):
        W.fetch(NAME)
    assert not _local(tmp_path).exists() and conversions == [] and _converted(tmp_path) == []
    assert not list((tmp_path / "cache" / "downloads").rglob("*.pkl"))   # no temporary either
    assert not [p for p in (tmp_path / "cache" / "downloads").rglob("tmp*")]
    # a cached copy that does not match (offline): removed too
    monkeypatch.setitem(W.REGISTRY, NAME, dataclasses.replace(W.REGISTRY[NAME], sha256=None))
    W.fetch(NAME)
    _with_sha(monkeypatch, "0" * 64)
    monkeypatch.setenv("SINGREF6D_OFFLINE", "1")
    with pytest.raises(ValueError, match="corrupted download.*removed"):
        W.fetch(NAME)
    assert not _local(tmp_path).exists()


@pytest.mark.filterwarnings("ignore:Detected pickle protocol")   # torch.load of the garbage
def test_garbage_pkl_is_an_error_naming_the_file_and_nothing_is_kept(github, tiny_pkl, tmp_path,
                                                                     monkeypatch):
    github.body[PKL] = b"\x80\x04garbage, not a checkpoint" * 37
    with pytest.raises(CheckpointFileError) as e:
        W.fetch(NAME)
    assert str(_local(tmp_path)) in str(e.value) and "fetch pointdsc-3dmatch" in str(e.value)
    assert _converted(tmp_path) == [] and not _local(tmp_path).exists()
    # nothing a later offline run could pick up
    monkeypatch.setenv("SINGREF6D_OFFLINE", "1")
    with pytest.raises(W.WeightsNotCachedError):
        W.fetch(NAME)
    # once the server sends the right bytes, it works
    monkeypatch.delenv("SINGREF6D_OFFLINE")
    github.body.clear()
    assert W.fetch(NAME).exists() and len(_converted(tmp_path)) == 1


def test_cli_list_shows_the_urls_and_fetch_prints_the_path(github, capsys):
    from singref6d_jax.cli import main

    assert main(["weights", "list"]) == 0
    out = capsys.readouterr().out
    for name, rel in (("pointdsc-3dmatch", "PointDSC_3DMatch_release"),
                      ("pointdsc-kitti", "PointDSC_KITTI_release")):
        url = f"https://raw.githubusercontent.com/XuyangBai/PointDSC/master/snapshot/{rel}/models/model_best.pkl"
        assert W.REGISTRY[name].url == url
        line = next(line for line in out.splitlines() if line.startswith(name + " "))
        assert url in line and "no licence stated" in line and "pointdsc" in line
    assert "dav2-vits" in out and "URL downloads" in out
    assert main(["weights", "fetch", NAME]) == 0
    line = capsys.readouterr().out.strip().splitlines()[-1]
    assert line.startswith(NAME + ": ") and line.endswith(".npz")
    assert W.main(["fetch", NAME]) == 0 and github.gets == {PKL: 1, CFG: 1}


def test_cli_convert_and_local_pkl_convert_once(tiny_pkl, tmp_path, monkeypatch, conversions,
                                                capsys):
    monkeypatch.setenv("SINGREF6D_CACHE", str(tmp_path / "cache"))
    src = tmp_path / "model_best.pkl"           # the official name: the kind from its keys
    src.write_bytes(tiny_pkl)
    assert W.guess_kind(src) == "pointdsc"
    from singref6d_jax.cli import main

    out = tmp_path / "x.npz"
    assert main(["weights", "convert", str(src), "--out", str(out)]) == 0
    assert out.exists() and out.with_suffix(".json").exists()
    # resolve_weights: an official .pkl converted once into the cache, a .npz as it is
    a = W.resolve_weights(src, "pointdsc")
    n = len(conversions)
    assert W.resolve_weights(src, "pointdsc") == a and len(conversions) == n
    assert W.resolve_weights(out, "pointdsc") == out
    # the release's config.json beside it (release layout) is a different conversion
    rel = tmp_path / "PointDSC_3DMatch_release"
    (rel / "models").mkdir(parents=True)
    (rel / "models" / "model_best.pkl").write_bytes(tiny_pkl)
    (rel / "config.json").write_text(json.dumps(CONFIG))
    b = W.resolve_weights(rel / "models" / "model_best.pkl", "pointdsc")
    assert b != a and b.parent == a.parent
    assert "config.json" in b.with_suffix(".json").read_text()
    with pytest.raises(FileNotFoundError, match=r"pointdsc_weights.*nope\.pkl"):
        W.resolve_weights(tmp_path / "nope.pkl", "pointdsc")


def test_names_kinds_and_sizes():
    with pytest.raises(ValueError, match="a pointdsc checkpoint, expected a depth one"):
        W.resolve_weights("pointdsc-3dmatch", "depth")
    with pytest.raises(ValueError, match="a pointdsc checkpoint, expected a loftr one"):
        W.resolve_weights("pointdsc-kitti", "loftr")
    with pytest.raises(ValueError, match="pointdsc-3dmatch"):
        W.resolve_weights("pointdsc-nope", "pointdsc")
    assert W.guess_kind("PointDSC_3dmatch.pth") == "pointdsc"     # by name, not read
    assert "pointdsc" in W.KINDS and ".pkl" in W.RAW_SUFFIXES
    for name in ("pointdsc-3dmatch", "pointdsc-kitti"):
        c = W.REGISTRY[name]
        assert c.kind == "pointdsc" and c.sha256 is None and c.config_url.endswith("/config.json")
        assert c.url.startswith(D.GITHUB + "/XuyangBai/PointDSC/master/snapshot/")
    # the size column: the releases' architecture (in_dim 6, 12 layers, 128 channels)
    from testing.references import official_pointdsc

    sd = official_pointdsc(num_layers=12, num_channels=128).state_dict()
    n = sum(v.numel() for v in sd.values() if v.is_floating_point())
    assert n == 1_059_811
    for name in ("pointdsc-3dmatch", "pointdsc-kitti"):
        assert W.REGISTRY[name].size == f"~{n * 4 / 1e6:.1f} MB" == "~4.2 MB"


def test_mirror_url_and_cache_layout(monkeypatch):
    url = D.GITHUB + "/o/r/main/a/b.pkl"
    monkeypatch.delenv("SINGREF6D_GITHUB_ENDPOINT", raising=False)
    assert D.mirror_url(url) == url
    monkeypatch.setenv("SINGREF6D_GITHUB_ENDPOINT", "http://mirror.example:8080/gh/")
    assert D.mirror_url(url) == "http://mirror.example:8080/gh/o/r/main/a/b.pkl"
    assert D.mirror_url("https://elsewhere.example/x.pkl") == "https://elsewhere.example/x.pkl"
    assert D.cache_relpath(url) == "raw.githubusercontent.com/o/r/main/a/b.pkl"
    with pytest.raises(ValueError, match="url"):
        D.cache_relpath("https://h.example/../x.pkl")
