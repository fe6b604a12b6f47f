"""Shared pieces of the converters: flat ``.npz`` + JSON sidecar I/O and strict key checks.

A converted checkpoint is two files:

* ``OUT.npz``: a flat mapping ``"a/b/c" -> float32 array`` (our param tree flattened with
  ``/``), loaded with ``allow_pickle=False``;
* ``OUT.json``: the model config (a JSON object) plus ``"format"`` and ``"kind"`` fields.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Mapping

import numpy as np

FORMAT_VERSION = 1


class CheckpointMismatchError(ValueError):
    """Raised when a checkpoint does not match the expected parameter layout exactly."""


def flatten_tree(tree: Mapping[str, Any], prefix: str = "") -> dict[str, np.ndarray]:
    """Nested dict -> ``{"a/b/c": array}``."""
    out: dict[str, np.ndarray] = {}
    for k, v in tree.items():
        if "/" in str(k):
            raise ValueError(f"tree key {k!r}: got a '/' in a key, expected keys without '/'")
        key = f"{prefix}/{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(flatten_tree(v, key))
        else:
            out[key] = np.asarray(v)
    return out


def unflatten_tree(flat: Mapping[str, Any]) -> dict[str, Any]:
    """``{"a/b/c": array}`` -> nested dict."""
    tree: dict[str, Any] = {}
    for key, v in flat.items():
        parts = key.split("/")
        node = tree
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"flat key {key!r}: prefix collides with a leaf")
        node[parts[-1]] = v
    return tree


def shape_tree(tree: Mapping[str, Any]) -> dict[str, tuple[int, ...]]:
    """Flat ``{"a/b": shape}`` of a nested tree of arrays (or ShapeDtypeStructs)."""
    return {k: tuple(np.shape(v)) if not hasattr(v, "shape") else tuple(v.shape)
            for k, v in flatten_tree_any(tree).items()}


def flatten_tree_any(tree: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Like :func:`flatten_tree` but keeps leaves as they are (no ``np.asarray``)."""
    out: dict[str, Any] = {}
    for k, v in tree.items():
        key = f"{prefix}/{k}" if prefix else str(k)
        if isinstance(v, Mapping):
            out.update(flatten_tree_any(v, key))
        else:
            out[key] = v
    return out


def check_exact_keys(expected: Mapping[str, tuple[int, ...]], got: Mapping[str, tuple[int, ...]],
                     what: str) -> None:
    """Raise :class:`CheckpointMismatchError` unless ``got`` has exactly the keys and shapes
    of ``expected``; the message lists every missing, unexpected and mis-shaped key."""
    missing = sorted(set(expected) - set(got))
    unexpected = sorted(set(got) - set(expected))
    misshaped = sorted(k for k in set(expected) & set(got)
                       if tuple(expected[k]) != tuple(got[k]))
    if missing or unexpected or misshaped:
        lines = [f"{what}: checkpoint does not match the expected parameter layout"]
        if missing:
            lines.append(f"  missing ({len(missing)}): " + ", ".join(missing[:50])
                         + (" ..." if len(missing) > 50 else ""))
        if unexpected:
            lines.append(f"  unexpected ({len(unexpected)}): " + ", ".join(unexpected[:50])
                         + (" ..." if len(unexpected) > 50 else ""))
        if misshaped:
            lines.append(f"  mis-shaped ({len(misshaped)}): " + ", ".join(
                f"{k} got {tuple(got[k])} expected {tuple(expected[k])}" for k in misshaped[:50]))
        raise CheckpointMismatchError("\n".join(lines))


def save_npz(path: str | Path, params: Mapping[str, Any], config: Mapping[str, Any],
             kind: str) -> tuple[Path, Path]:
    """Write ``params`` (nested dict) to ``path`` (.npz) and ``config`` to the ``.json``
    sidecar beside it. Arrays are stored as float32 (ints/bools kept). Returns both paths."""
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    flat = {}
    for k, v in flatten_tree(params).items():
        v = np.asarray(v)
        flat[k] = v.astype(np.float32) if np.issubdtype(v.dtype, np.floating) else v
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **flat)
    tmp.replace(path)
    side = path.with_suffix(".json")
    meta = {"format": FORMAT_VERSION, "kind": kind, "config": dict(config)}
    side.write_text(json.dumps(meta, indent=2, sort_keys=True))
    return path, side


def load_npz(path: str | Path, kind: str | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """Read a converted checkpoint. Returns ``(nested params, config dict)``.

    Raises ``FileNotFoundError`` when either file is missing and ``ValueError`` when the
    sidecar's ``kind`` differs from ``kind``.
    """
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_suffix(".npz")
    side = path.with_suffix(".json")
    if not path.exists():
        raise FileNotFoundError(f"converted weights not found: {path}")
    if not side.exists():
        raise FileNotFoundError(f"config sidecar not found: {side} (written by convert_weights.py)")
    meta = json.loads(side.read_text())
    if kind is not None and meta.get("kind") != kind:
        raise ValueError(f"{path}: got a checkpoint of kind {meta.get('kind')!r}, expected {kind!r}")
    with np.load(path, allow_pickle=False) as z:
        flat = {k: z[k] for k in z.files}
    return unflatten_tree(flat), meta["config"]


def read_torch_state_dict(src: str | Path) -> dict[str, np.ndarray]:
    """Load a PyTorch ``.pth``/``.ckpt``/``.bin`` or a ``.safetensors`` file into a flat
    ``{name: float32 ndarray}`` dict. Lightning checkpoints (weights under
    ``"state_dict"``) and ``{"model": ...}`` wrappers are unwrapped."""
    src = Path(src)
    if not src.exists():
        raise FileNotFoundError(f"checkpoint not found: {src}")
    if src.suffix == ".safetensors":
        from safetensors.numpy import load_file
        sd = load_file(str(src))
    else:
        import torch  # only needed for conversion
        obj = torch.load(str(src), map_location="cpu", weights_only=True)
        for wrapper in ("state_dict", "model", "module"):
            if isinstance(obj, dict) and wrapper in obj and isinstance(obj[wrapper], dict):
                obj = obj[wrapper]
        if not isinstance(obj, dict):
            raise ValueError(f"{src}: got a {type(obj).__name__}, expected a state dict")
        sd = {k: v.detach().cpu().float().numpy() if v.is_floating_point() else v.cpu().numpy()
              for k, v in obj.items() if hasattr(v, "detach")}
    return {k: np.asarray(v) for k, v in sd.items()}
