"""Named pretrained checkpoints: fetch (Hugging Face hub cache, or a URL) -> convert -> cache.

Every place that takes weights (``load_params``, ``python -m singref6d_jax
pose/depth/match/demo``, ``scripts/evaluate.py``, ``scripts/train.py``) accepts, through
:func:`resolve_weights`:

* a converted ``.npz`` (used as is);
* an official, unconverted file (``.pth``, ``.pt``, ``.ckpt``, ``.safetensors``, ``.bin``):
  converted once into the converted-weights cache (a one-line note on stderr);
* an official PointDSC ``.pkl`` (``snapshot/<release>/models/model_best.pkl``; the release's
  ``config.json`` beside it or one folder up is used when present, and keys the cache);
* a registry name (:data:`REGISTRY`, ``python -m singref6d_jax weights list``), e.g.
  ``dav2-metric-hypersim-vits``, ``loftr-outdoor`` or ``pointdsc-3dmatch``;
* ``hf://owner/repo/path/in/repo[@revision]`` (conversion options inferred from the file
  name, as ``weights convert`` does).

Downloads go through ``huggingface_hub.hf_hub_download``, so ``HF_HOME`` /
``HF_HUB_CACHE``, ``HF_HUB_OFFLINE``, ``HF_ENDPOINT``, resumable downloads and the progress
bar behave as in every hub client (the environment is read at call time). A downloaded
file whose hub ETag is a sha256 (every LFS file) is checked against it; a mismatch removes
the download and raises. Converted files live in the cache :func:`cache_dir` (env
``SINGREF6D_CACHE``, else ``$XDG_CACHE_HOME/singref6d_jax/weights``, else
``~/.cache/singref6d_jax/weights``) under ``<sha256 of the source file>/<kind>-<options
hash>.npz`` (+ ``.json`` sidecar), written into a temporary directory and moved in with
``os.replace`` (sidecar first, ``.npz`` last), so a ``.npz`` present there is complete. A
second call finds it without converting, and works offline (``HF_HUB_OFFLINE=1``).

The PointDSC releases (``pointdsc-3dmatch``, ``pointdsc-kitti``) are files in the official
git repository, not on the hub: :mod:`singref6d_jax.download` fetches them with pooch
(hash check when a sha256 is known, retries, progress bar) from
``https://raw.githubusercontent.com`` (``SINGREF6D_GITHUB_ENDPOINT`` overrides it: a
mirror, or the tests' loopback server) into :func:`download_dir`, ``<cache>/downloads/
raw.githubusercontent.com/XuyangBai/PointDSC/master/snapshot/<release>/...`` (the
``model_best.pkl`` and the release's ``config.json``, whose settings the converter keeps),
each written to a temporary file and renamed. The converted file is keyed, as above, by the
sha256 of the downloaded ``.pkl``. ``SINGREF6D_OFFLINE=1`` (or ``HF_HUB_OFFLINE=1``) turns
both kinds of download off: whatever is cached is used, anything else raises
:class:`WeightsNotCachedError` naming ``singref6d weights fetch NAME``.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Mapping, Optional

from singref6d_jax.download import (GITHUB, WeightsNotCachedError, fetch_url, offline,
                                    sha256_file)

__all__ = ["Checkpoint", "REGISTRY", "register", "cache_dir", "download_dir", "resolve_weights",
           "fetch", "convert_to_cache", "convert_file", "WeightsNotCachedError", "main",
           "add_weights_args", "run_weights_args"]

KINDS = ("depth", "loftr", "pointdsc")
RAW_SUFFIXES = (".pth", ".pt", ".ckpt", ".safetensors", ".bin", ".pkl")
_SHA256 = re.compile(r"[0-9a-f]{64}")


@dataclasses.dataclass(frozen=True)
class Checkpoint:
    """One named checkpoint: where it lives (the hub, or a URL), what it is and how to
    convert it.

    ``options``: keyword arguments of the converter (depth: ``encoder``, ``metric``,
    ``max_depth`` [, ``num_heads``, ``layer_idx``, ``pos_interp``]; loftr:
    ``temp_bug_fix``). ``sha256``: the source file's, when known (checked after download).
    ``url``: when set, the file is downloaded from there (:mod:`singref6d_jax.download`)
    instead of the hub (``repo_id`` / ``filename`` / ``revision`` then only describe it);
    ``config_url``: a settings file downloaded beside it and handed to the converter
    (pointdsc: ``config_json``)."""

    name: str
    kind: str                     # "depth" (Depth-Anything-V2), "loftr" or "pointdsc"
    repo_id: str
    filename: str
    revision: str
    format: str
    licence: str
    purpose: str
    options: Mapping = dataclasses.field(default_factory=dict)
    sha256: Optional[str] = None
    size: str = "?"               # approximate download size (float32 parameters x 4 bytes)
    url: Optional[str] = None
    config_url: Optional[str] = None


# parameter counts: DAv2 from the official README (24.8M / 97.5M / 335.3M; our
# count_params agrees), LoFTR counted on kornia's LoFTR(pretrained=None): 11,561,456
_DAV2_SIZE = {"vits": "~99 MB", "vitb": "~390 MB", "vitl": "~1.3 GB"}
_LOFTR_SIZE = "~46 MB"
# PointDSC (in_dim 6, 12 layers, 128 channels, as both releases' config.json), counted on
# testing.references.official_pointdsc(num_layers=12, num_channels=128): 1,053,667
# parameters + 6,144 BatchNorm running statistics = 1,059,811 float32 values (4.24 MB;
# torch.save of that state dict is 4,367,219 bytes)
_POINTDSC_SIZE = "~4.2 MB"
_POINTDSC_REPO = "XuyangBai/PointDSC"


def _dav2(size: str, enc: str, licence: str) -> list:
    sizes = {"vits": "Small", "vitb": "Base", "vitl": "Large"}
    out = [Checkpoint(f"dav2-{enc}", "depth", f"depth-anything/Depth-Anything-V2-{sizes[enc]}",
                      f"depth_anything_v2_{enc}.pth", "main", "official .pth", licence,
                      f"relative (disparity) depth, DAv2-{size}",
                      {"encoder": enc, "metric": False}, size=_DAV2_SIZE[enc])]
    for ds, pretty, md, where in (("hypersim", "Hypersim", 20.0, "indoor"),
                                  ("vkitti", "VKITTI", 80.0, "outdoor")):
        out.append(Checkpoint(
            f"dav2-metric-{ds}-{enc}", "depth",
            f"depth-anything/Depth-Anything-V2-Metric-{pretty}-{sizes[enc]}",
            f"depth_anything_v2_metric_{ds}_{enc}.pth", "main", "official .pth", "apache-2.0",
            f"metric depth, {where} (max_depth {md:g} m), DAv2-{size}",
            {"encoder": enc, "metric": True, "max_depth": md}, size=_DAV2_SIZE[enc]))
    return out


def _loftr(name: str, filename: str, tbf: bool, purpose: str) -> Checkpoint:
    return Checkpoint(name, "loftr", "kornia/loftr", filename, "main",
                      "official Lightning .ckpt (kornia's mirror)", "apache-2.0", purpose,
                      {"temp_bug_fix": tbf}, size=_LOFTR_SIZE)


def _pointdsc(name: str, release: str, purpose: str) -> Checkpoint:
    base = f"{GITHUB}/{_POINTDSC_REPO}/master/snapshot/{release}"
    return Checkpoint(name, "pointdsc", _POINTDSC_REPO,
                      f"snapshot/{release}/models/model_best.pkl", "master",
                      "official torch.save state dict (.pkl in the git repository)",
                      "no licence stated (research code)", purpose, size=_POINTDSC_SIZE,
                      url=f"{base}/models/model_best.pkl", config_url=f"{base}/config.json")


#: The one table of named checkpoints.
#:
#: Sources and what could be checked offline: the LoFTR repo id ``kornia/loftr`` and its
#: file names come from kornia's ``kornia/feature/loftr/loftr.py`` (``hf_url("loftr",
#: ...)``: ``loftr_outdoor.ckpt``, ``loftr_indoor_ds_new.ckpt``, ``loftr_indoor.ckpt``;
#: kornia's ``indoor`` is the official ``indoor_ds`` with the old positional encoding, only
#: ``indoor_ds_new`` uses the fixed one, ``temp_bug_fix=True``). The DAv2 repo ids and file
#: names follow the official Depth-Anything-V2 READMEs (stored hub pages confirm
#: ``Depth-Anything-V2-Metric-Hypersim-Large`` / ``..._vitl.pth`` and the Small / Base /
#: VKITTI repo names); the Base/Large relative and VKITTI Base/Large file names are the
#: pattern, not seen file by file. Licences: DAv2-Small apache-2.0, DAv2 Base/Large
#: cc-by-nc-4.0 (the official README); the metric repos' hub cards say apache-2.0 (seen for
#: Hypersim Base/Large, assumed for the others); LoFTR apache-2.0. Revisions: every entry
#: is ``"main"`` -- no commit hash could be pinned offline -- and no ``sha256`` is recorded;
#: the download is still checked against the hub's LFS sha256 ETag.
#:
#: PointDSC: the official repository (``XuyangBai/PointDSC``, branch ``master``) keeps its
#: two releases as files, ``snapshot/PointDSC_{3DMatch,KITTI}_release/models/model_best.pkl``
#: (a ``torch.save``\ d state dict) + ``config.json`` (in_dim 6, 12 layers, 128 channels,
#: k 40; sigma_d / inlier_threshold 0.1 / 0.1 m for 3DMatch, 1.2 / 0.6 m for KITTI). Its
#: README states no licence and the repository has no licence file. No sha256 is recorded
#: (none is published); the converted cache is keyed by the downloaded file's sha256.
REGISTRY: dict[str, Checkpoint] = {c.name: c for c in (
    *_dav2("Small", "vits", "apache-2.0"),
    *_dav2("Base", "vitb", "cc-by-nc-4.0"),
    *_dav2("Large", "vitl", "cc-by-nc-4.0"),
    _loftr("loftr-outdoor", "loftr_outdoor.ckpt", False, "matching, outdoor (MegaDepth)"),
    _loftr("loftr-indoor", "loftr_indoor.ckpt", False, "matching, indoor (ScanNet), old PE"),
    _loftr("loftr-indoor-ds-new", "loftr_indoor_ds_new.ckpt", True,
           "matching, indoor (ScanNet), fixed PE"),
    _pointdsc("pointdsc-3dmatch", "PointDSC_3DMatch_release",
              "registration (PointDSC), 3DMatch indoor scenes, sigma_d 0.1 m"),
    _pointdsc("pointdsc-kitti", "PointDSC_KITTI_release",
              "registration (PointDSC), KITTI outdoor, sigma_d 1.2 m"),
)}


def register(entry: Checkpoint, registry: Optional[dict] = None) -> Checkpoint:
    """Add (or replace) ``entry`` in ``registry`` (default: :data:`REGISTRY`)."""
    if entry.kind not in KINDS:
        raise ValueError(f"kind: got {entry.kind!r}, expected one of {KINDS}")
    (REGISTRY if registry is None else registry)[entry.name] = entry
    return entry


def cache_dir() -> Path:
    """The converted-weights cache: ``$SINGREF6D_CACHE``, else
    ``$XDG_CACHE_HOME/singref6d_jax/weights``, else ``~/.cache/singref6d_jax/weights``."""
    env = os.environ.get("SINGREF6D_CACHE")
    if env:
        return Path(env).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache")
    return Path(base) / "singref6d_jax" / "weights"


def download_dir() -> Path:
    """Where URL checkpoints are downloaded: ``cache_dir() / "downloads"``, under
    ``<host>/<path of the URL>`` (:mod:`singref6d_jax.download`)."""
    return cache_dir() / "downloads"


def _note(msg: str) -> None:
    print(f"singref6d: {msg}", file=sys.stderr)


def _options_key(kind: str, options: Mapping) -> str:
    options = dict(options)
    if options.get("config_json") is not None:      # a settings file: keyed by its content
        options["config_json"] = sha256_file(options["config_json"])
    blob = json.dumps({"kind": kind, **options}, sort_keys=True, default=list)
    return hashlib.sha256(blob.encode()).hexdigest()[:10]


# ------------------------------------------------------------------------------- convert

def guess_kind(path) -> str:
    """``"depth"``, ``"loftr"`` or ``"pointdsc"`` for an official file, from its name, else
    its keys."""
    low = Path(path).name.lower()
    if "loftr" in low or low.startswith(("outdoor_ds", "indoor_ds")):
        return "loftr"
    if "pointdsc" in low:
        return "pointdsc"
    if "depth_anything" in low or "dav2" in low or "depth-anything" in low:
        return "depth"
    from singref6d_jax.convert.common import read_torch_state_dict

    keys = list(read_torch_state_dict(path))
    if any("loftr_coarse." in k for k in keys):
        return "loftr"
    if any(k.startswith(("pretrained.", "depth_head.", "module.pretrained.", "backbone.embeddings."))
           for k in keys):
        return "depth"
    if any(k.removeprefix("module.").startswith(
            ("encoder.blocks.PointCN_layer_", "encoder.layer0.", "classification."))
           for k in keys):
        return "pointdsc"
    raise ValueError(f"--kind: {path}: neither the name nor the keys tell a Depth-Anything-V2 "
                     "from a LoFTR or a PointDSC checkpoint, expected --kind "
                     + " / ".join(KINDS))


def convert_file(src, kind: str, out, options: Optional[Mapping] = None):
    """Convert the official file ``src`` with our converter of ``kind`` into ``out`` (.npz
    + .json). Returns ``(npz path, json path, cfg)``."""
    options = dict(options or {})
    if kind == "depth":
        from singref6d_jax.convert.depth import convert_file as conv

        if "layer_idx" in options and options["layer_idx"] is not None:
            options["layer_idx"] = list(options["layer_idx"])
        return conv(src, out, **options)
    if kind == "loftr":
        from singref6d_jax.convert.loftr import convert_checkpoint

        return convert_checkpoint(src, out, temp_bug_fix=options.get("temp_bug_fix"))
    if kind == "pointdsc":
        from singref6d_jax.convert.pointdsc import convert_checkpoint

        return convert_checkpoint(src, out, config_json=options.get("config_json"))
    raise ValueError(f"kind: got {kind!r}, expected one of {KINDS}")


def convert_to_cache(src, kind: str, options: Optional[Mapping] = None, *,
                     sha256: Optional[str] = None, label: str = "") -> Path:
    """The cached conversion of the official file ``src``: converted (once) into
    :func:`cache_dir` keyed by the file's sha256 (``sha256`` when the caller knows it) and
    the options. Returns the ``.npz`` path."""
    src = Path(src)
    options = dict(options or {})
    digest = sha256 or sha256_file(src)
    dest = cache_dir() / digest / f"{kind}-{_options_key(kind, options)}.npz"
    if dest.exists() and dest.with_suffix(".json").exists():
        return dest
    _note(f"converting {label or src} -> {dest} (once; cached)")
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".tmp-", dir=dest.parent))
    try:
        # the converters read the official file name (metric / hypersim / indoor_ds_new...)
        npz, side, _ = convert_file(src, kind, tmp / (src.stem + ".npz"), options)
        os.replace(side, dest.with_suffix(".json"))
        os.replace(npz, dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return dest


# ------------------------------------------------------------------------------ download

def _hf_cache() -> Optional[str]:
    if os.environ.get("HF_HUB_CACHE"):
        return os.environ["HF_HUB_CACHE"]
    if os.environ.get("HF_HOME"):
        return os.path.join(os.path.expanduser(os.environ["HF_HOME"]), "hub")
    return None


def _download(repo_id: str, filename: str, revision: str, fetch_hint: str) -> Path:
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import LocalEntryNotFoundError

    offline_ = offline()
    kw = {}
    if os.environ.get("HF_ENDPOINT"):
        kw["endpoint"] = os.environ["HF_ENDPOINT"].rstrip("/")
    try:
        return Path(hf_hub_download(repo_id, filename, revision=revision, cache_dir=_hf_cache(),
                                    local_files_only=offline_, **kw))
    except LocalEntryNotFoundError as e:
        why = ("offline (SINGREF6D_OFFLINE / HF_HUB_OFFLINE is set)" if offline_
               else "the hub could not be reached")
        raise WeightsNotCachedError(
            f"{repo_id}/{filename}@{revision}: not in the local cache and {why}; run "
            f"`{fetch_hint}` while online (or pass a local file). ({type(e).__name__})") from None


def _verify(path: Path, expected: Optional[str]) -> str:
    """sha256 of the downloaded ``path``, checked against ``expected`` and against the hub
    blob name when that is an LFS sha256; a mismatch deletes the download and raises."""
    blob = Path(os.path.realpath(path))
    want = expected or (blob.name if _SHA256.fullmatch(blob.name) else None)
    got = sha256_file(blob)
    if want is not None and got != want:
        for p in {blob, path}:
            try:
                os.remove(p)
            except OSError:
                pass
        raise ValueError(f"{path.name}: corrupted download (sha256 {got}, expected {want}); "
                         "it was removed, run the command again")
    return got


def _fetch_hub(repo_id: str, filename: str, revision: str, kind: str, options: Mapping,
               sha256: Optional[str], label: str, hint: str) -> Path:
    path = _download(repo_id, filename, revision, hint)
    blob = os.path.basename(os.path.realpath(path))
    # an LFS blob is named by its sha256: the converted file exists only if it was verified
    key = sha256 or (blob if _SHA256.fullmatch(blob) else None)
    if key is not None:
        dest = cache_dir() / key / f"{kind}-{_options_key(kind, options)}.npz"
        if dest.exists() and dest.with_suffix(".json").exists():
            return dest
    digest = _verify(path, sha256)
    return convert_to_cache(path, kind, options, sha256=digest, label=label)


def _fetch_url(entry: Checkpoint, hint: str) -> Path:
    """Download ``entry.url`` (and ``entry.config_url``) into :func:`download_dir`, convert
    once. A downloaded file that cannot be read as a checkpoint is removed (so that the next
    run downloads it again) and the converter's error, naming the file, is raised."""
    from singref6d_jax.checkpoint import CheckpointFileError

    src = fetch_url(entry.url, download_dir(), sha256=entry.sha256, hint=hint)
    options = dict(entry.options)
    if entry.config_url:
        options["config_json"] = str(fetch_url(entry.config_url, download_dir(), hint=hint))
    try:
        return convert_to_cache(src, entry.kind, options, sha256=sha256_file(src),
                                label=entry.name)
    except CheckpointFileError as e:
        os.remove(src)
        raise CheckpointFileError(f"{e} [downloaded from {entry.url}; the download was removed, "
                                  f"run `{hint}` again]") from None


def fetch(name: str, *, registry: Optional[Mapping] = None) -> Path:
    """Download (hub cache, or the download folder for a URL entry) and convert the named
    checkpoint; the converted ``.npz`` path."""
    entry = _lookup(name, registry)
    if entry.url:
        return _fetch_url(entry, f"singref6d weights fetch {name}")
    return _fetch_hub(entry.repo_id, entry.filename, entry.revision, entry.kind, entry.options,
                      entry.sha256, name, f"singref6d weights fetch {name}")


def _lookup(name: str, registry: Optional[Mapping] = None, what: str = "weights") -> Checkpoint:
    reg = REGISTRY if registry is None else registry
    if name not in reg:
        raise ValueError(f"{what}: got {name!r}, not a file, expected a known checkpoint name ("
                         + ", ".join(sorted(reg)) + "), a file or hf://owner/repo/file[@rev]")
    return reg[name]


def _parse_hf(spec: str) -> tuple[str, str, str]:
    body = spec[len("hf://"):]
    rev = "main"
    if "@" in body:
        body, rev = body.rsplit("@", 1)
    parts = body.split("/")
    if len(parts) < 3 or not all(parts) or not rev:
        raise ValueError(f"weights: got {spec!r}, expected hf://owner/repo/path/in/repo[@revision]")
    return "/".join(parts[:2]), "/".join(parts[2:]), rev


def _infer_options(kind: str, filename: str) -> dict:
    if kind == "loftr":
        from singref6d_jax.convert.loftr import infer_temp_bug_fix

        tbf = infer_temp_bug_fix(filename)
        return {} if tbf is None else {"temp_bug_fix": tbf}
    return {}


def _local_options(kind: str, path: Path, config_json=None) -> dict:
    """:func:`_infer_options` for a local file; pointdsc: ``config_json`` (given, else the
    release's ``config.json`` beside ``path`` or one folder up, ``<release>/models/x.pkl``,
    as the converter looks for it), so that the cache key covers the settings file."""
    opts = _infer_options(kind, path.name)
    if kind == "pointdsc":
        found = [p for p in (path.parent / "config.json", path.parent.parent / "config.json")
                 if p.is_file()]
        if config_json is not None or found:
            opts["config_json"] = str(config_json if config_json is not None else found[0])
    return opts


def resolve_weights(spec, kind: str, *, registry: Optional[Mapping] = None,
                    what: Optional[str] = None) -> Path:
    """The converted ``.npz`` for ``spec`` (see the module doc for the accepted forms).

    ``kind``: ``"depth"``, ``"loftr"`` or ``"pointdsc"`` (a registry entry of another kind
    is refused);
    ``what``: the argument name used in errors (default ``"{kind}_weights"``). Raises
    ``FileNotFoundError`` naming the argument and path for a missing file,
    ``ValueError`` listing the known names for an unknown one, and
    :class:`WeightsNotCachedError` when a download is needed while offline."""
    if kind not in KINDS:
        raise ValueError(f"kind: got {kind!r}, expected one of {KINDS}")
    what = what or f"{kind}_weights"
    s = os.fspath(spec)
    if s.startswith("hf://"):
        repo, filename, rev = _parse_hf(s)
        opts = _infer_options(kind, filename)
        return _fetch_hub(repo, filename, rev, kind, opts, None, s, f"singref6d weights fetch {s}")
    p = Path(s).expanduser()
    suffix = p.suffix.lower()
    if suffix == ".npz":
        if not p.exists():
            raise FileNotFoundError(f"{what}: file not found: {p}")
        return p
    if suffix in RAW_SUFFIXES:
        if not p.is_file():
            raise FileNotFoundError(f"{what}: file not found: {p}")
        return convert_to_cache(p, kind, _local_options(kind, p), label=str(p))
    if Path(s + ".npz").exists():            # a converted file named without its suffix
        return Path(s + ".npz")
    reg = REGISTRY if registry is None else registry
    if s in reg:
        entry = reg[s]
        if entry.kind != kind:
            raise ValueError(f"{what}: got {s!r}, a {entry.kind} checkpoint, expected a {kind} one")
        return fetch(s, registry=reg)
    if p.exists():
        raise ValueError(f"{what}: got {p}, expected a converted .npz or an official "
                         + "/".join(RAW_SUFFIXES) + " file")
    if os.sep in s or suffix:
        raise FileNotFoundError(f"{what}: file not found: {p}")
    _lookup(s, {k: v for k, v in reg.items() if v.kind == kind} or reg, what)
    raise AssertionError("unreachable")  # pragma: no cover


# ---------------------------------------------------------------------------------- CLI

def add_weights_args(p: argparse.ArgumentParser) -> None:
    """``weights list | fetch NAME... | convert FILE [--kind K] [--out OUT.npz]``."""
    sub = p.add_subparsers(dest="weights_cmd", required=True)
    sub.add_parser("list", help="the named checkpoints")
    f = sub.add_parser("fetch", help="download + convert named checkpoints (prints the paths)")
    f.add_argument("names", nargs="+", help="registry names or hf://owner/repo/file[@rev]")
    f.add_argument("--kind", choices=KINDS, default=None, help="for hf:// specs")
    c = sub.add_parser("convert", help="convert an official checkpoint file")
    c.add_argument("file")
    c.add_argument("--kind", choices=KINDS, default=None, help="default: from the name / keys")
    c.add_argument("--out", default=None, help="output .npz (default: into the cache)")
    c.add_argument("--config-json", default=None,
                   help="pointdsc: the release's config.json (default: beside the file)")


def _table(registry: Mapping) -> list[str]:
    rows = [("name", "kind", "source", "size", "licence", "for")]
    rows += [(c.name, c.kind, c.url or f"{c.repo_id}/{c.filename}@{c.revision}", c.size,
              c.licence, c.purpose) for c in registry.values()]
    n = len(rows[0]) - 1
    w = [max(len(r[i]) for r in rows) for i in range(n)]
    return ["  ".join(r[i].ljust(w[i]) for i in range(n)) + "  " + r[n] for r in rows]


def run_weights_args(args, registry: Optional[Mapping] = None) -> int:
    reg = REGISTRY if registry is None else registry
    if args.weights_cmd == "list":
        for line in _table(reg):
            print(line)
        print(f"converted-weights cache: {cache_dir()} (URL downloads: {download_dir()})")
        return 0
    if args.weights_cmd == "fetch":
        for name in args.names:
            if name.startswith("hf://"):
                kind = args.kind or guess_kind(_parse_hf(name)[1])
                path = resolve_weights(name, kind, registry=reg)
            else:
                path = fetch(name, registry=reg)
            print(f"{name}: {path}")
        return 0
    src = Path(args.file)
    if not src.is_file():
        raise FileNotFoundError(f"file: not found: {src}")
    kind = args.kind or guess_kind(src)
    opts = _local_options(kind, src, getattr(args, "config_json", None))
    if args.out:
        npz, side, _ = convert_file(src, kind, args.out, opts)
        print(f"wrote {npz} and {side}")
    else:
        print(convert_to_cache(src, kind, opts, label=str(src)))
    return 0


def main(argv=None) -> int:
    """``python -m singref6d_jax.weights {list,fetch,convert}`` (same as ``singref6d weights``)."""
    ap = argparse.ArgumentParser(prog="singref6d weights", description=__doc__.split("\n\n")[0])
    add_weights_args(ap)
    args = ap.parse_args(argv)
    try:
        return run_weights_args(args)
    except (ValueError, OSError) as e:
        print(f"singref6d weights: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
