"""Plain URL downloads for the named checkpoints that are not on the Hugging Face hub (files
kept in a git repository, e.g. the official PointDSC releases on GitHub), through ``pooch``.

:func:`fetch_url` keeps one copy of each file in a download folder (for the named
checkpoints :func:`singref6d_jax.weights.download_dir`, ``<converted-weights cache>/
downloads``) under ``<host>/<path of the URL>``, e.g.
``downloads/raw.githubusercontent.com/XuyangBai/PointDSC/master/snapshot/
PointDSC_3DMatch_release/models/model_best.pkl``. pooch streams the body into a temporary
file in that folder, checks its sha256 when one is known and only then moves it to its
name (same folder: an atomic rename), so a file present under its name is complete; it
retries a failed download (:data:`RETRIES`) and shows a progress bar (tqdm) on stderr.

Environment (read at call time):

* ``SINGREF6D_GITHUB_ENDPOINT`` (default ``https://raw.githubusercontent.com``): where
  ``https://raw.githubusercontent.com/...`` URLs are fetched from (a mirror, or a loopback
  server in the tests). The download folder is keyed by the original URL, so a mirror
  fills the same cache.
* ``SINGREF6D_OFFLINE=1`` (or ``HF_HUB_OFFLINE=1``, the hub's switch, honoured too): no
  network access; a file not in the download folder raises
  :class:`WeightsNotCachedError`, as does a server that cannot be reached.

No sha256 is published for the PointDSC releases: with ``sha256=None`` a file is trusted as
downloaded (and never downloaded again while it is there: delete it to refresh); a known
``sha256`` is checked on every download and on the cached file (a mismatch removes it and
raises). This module imports neither JAX nor torch.
"""

from __future__ import annotations

import hashlib
import os
import urllib.parse
from pathlib import Path
from typing import Optional

__all__ = ["WeightsNotCachedError", "fetch_url", "github_endpoint", "mirror_url",
           "cache_relpath", "offline", "sha256_file", "GITHUB", "ENDPOINT_ENV", "OFFLINE_ENVS",
           "RETRIES"]

GITHUB = "https://raw.githubusercontent.com"
ENDPOINT_ENV = "SINGREF6D_GITHUB_ENDPOINT"
OFFLINE_ENVS = ("SINGREF6D_OFFLINE", "HF_HUB_OFFLINE")
#: further tries after a failed download (connection error, truncated body, bad hash)
RETRIES = 2


class WeightsNotCachedError(FileNotFoundError):
    """A checkpoint that must be downloaded, while offline (or the server is unreachable) and
    nothing is cached; the message names the ``singref6d weights fetch`` command."""


def env_true(name: str) -> bool:
    return os.environ.get(name, "").strip().upper() in ("1", "ON", "YES", "TRUE")


def offline() -> bool:
    """``SINGREF6D_OFFLINE`` or ``HF_HUB_OFFLINE`` is set (``1``/``ON``/``YES``/``TRUE``)."""
    return any(env_true(n) for n in OFFLINE_ENVS)


def sha256_file(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 23), b""):
            h.update(chunk)
    return h.hexdigest()


def github_endpoint() -> str:
    """``$SINGREF6D_GITHUB_ENDPOINT`` (no trailing ``/``), else :data:`GITHUB`."""
    return (os.environ.get(ENDPOINT_ENV) or GITHUB).rstrip("/")


def mirror_url(url: str) -> str:
    """``url`` with its :data:`GITHUB` prefix replaced by :func:`github_endpoint`."""
    if url.startswith(GITHUB + "/"):
        return github_endpoint() + url[len(GITHUB):]
    return url


def cache_relpath(url: str) -> str:
    """``<host>/<path>`` of ``url``: its place in the download folder."""
    parts = urllib.parse.urlsplit(url)
    segs = [s for s in urllib.parse.unquote(parts.path).split("/") if s]
    if not parts.netloc or not segs or any(s in (".", "..") for s in segs):
        raise ValueError(f"url: got {url!r}, expected scheme://host/path/to/file")
    return "/".join([parts.netloc.replace(":", "_"), *segs])


def _remove(path: Path) -> None:
    try:
        os.remove(path)
    except OSError:
        pass


def _not_cached(url: str, local: Path, why: str, hint: str) -> WeightsNotCachedError:
    return WeightsNotCachedError(
        f"{url}: not in the download cache ({local}) and {why}; run `{hint}` while online "
        "(or pass a local file)")


def fetch_url(url: str, root, *, sha256: Optional[str] = None, hint: str = "",
              progressbar: bool = True) -> Path:
    """The local copy of ``url`` in the download folder ``root`` (downloaded when missing, or
    when ``sha256`` is given and the copy does not match it). Raises
    :class:`WeightsNotCachedError` (offline or unreachable, nothing cached; names ``hint``),
    ``ValueError`` for a download whose sha256 is not ``sha256`` (nothing is left under the
    file's name) and ``OSError`` for an HTTP error status."""
    rel = cache_relpath(url)
    local = Path(root) / rel
    hint = hint or f"singref6d weights fetch {url}"
    if offline():
        if not local.is_file():
            raise _not_cached(url, local, "offline (" + " / ".join(OFFLINE_ENVS) + " is set)", hint)
        if sha256 is not None and (got := sha256_file(local)) != sha256:
            _remove(local)
            raise ValueError(f"{local}: corrupted download (sha256 {got}, expected {sha256}); "
                             f"it was removed, run `{hint}` while online")
        return local
    import pooch
    import requests

    src = mirror_url(url)
    fetcher = pooch.create(path=root, base_url=src.rsplit("/", 1)[0] + "/",
                           registry={rel: f"sha256:{sha256}" if sha256 else None},
                           urls={rel: src}, retry_if_failed=RETRIES)
    try:
        return Path(fetcher.fetch(rel, progressbar=progressbar))
    except requests.exceptions.HTTPError as e:
        raise OSError(f"{src}: download failed ({e})") from None
    except requests.exceptions.RequestException as e:
        raise _not_cached(url, local, f"the download from {src} failed ({type(e).__name__})",
                          hint) from None
    except ValueError as e:
        if "hash" not in str(e).lower():
            raise
        _remove(local)            # a stale copy that did not match either
        raise ValueError(f"{src}: corrupted download ({e}); nothing was kept under {local}, "
                         f"run `{hint}` again") from None
