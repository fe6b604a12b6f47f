"""Shared pieces of the converters: reading PyTorch / safetensors state dicts.

The ``.npz`` + JSON sidecar format, the strict key checks and the tree helpers live in
:mod:`singref6d_jax.checkpoint` (models import that, never this package).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from singref6d_jax.checkpoint import CheckpointFileError


def _first_sentence(text: str) -> str:
    """The first sentence of an error message (torch's unpickling errors go on with advice
    about ``weights_only`` that does not apply to a corrupt file)."""
    line = text.strip().splitlines()[0]
    return line.split(". ")[0].rstrip(".")


def read_torch_state_dict(src: str | Path) -> dict[str, np.ndarray]:
    """Load a PyTorch ``.pth``/``.ckpt``/``.bin`` or a ``.safetensors`` file into a flat
    ``{name: float32 ndarray}`` dict. Lightning checkpoints (weights under
    ``"state_dict"``) and ``{"model": ...}`` wrappers are unwrapped. A file that exists but
    cannot be read (truncated, garbage bytes, not a checkpoint at all) raises
    :class:`~singref6d_jax.checkpoint.CheckpointFileError` naming it."""
    src = Path(src)
    if not src.exists():
        raise FileNotFoundError(f"checkpoint not found: {src}")
    if src.suffix == ".safetensors":
        from safetensors.numpy import load_file
        try:
            sd = load_file(str(src))
        except Exception as e:   # safetensors raises its own error types for bad headers
            raise CheckpointFileError(
                f"{src}: cannot be read as a .safetensors file ({type(e).__name__}: {e}); "
                "expected an official safetensors checkpoint (re-download it)") from None
    else:
        import torch  # only needed for conversion
        try:
            obj = torch.load(str(src), map_location="cpu", weights_only=True)
        except Exception as e:   # UnpicklingError, RuntimeError (bad zip), EOFError, ...
            raise CheckpointFileError(
                f"{src}: cannot be read as a PyTorch checkpoint ({type(e).__name__}"
                f"{': ' + _first_sentence(str(e)) if str(e) else ''}); expected a state dict "
                "saved by torch.save (.pth / .ckpt / .bin): the file is corrupt or not a "
                "checkpoint, re-download it") from None
        for wrapper in ("state_dict", "model", "module"):
            if isinstance(obj, dict) and wrapper in obj and isinstance(obj[wrapper], dict):
                obj = obj[wrapper]
        if not isinstance(obj, dict):
            raise ValueError(f"{src}: got a {type(obj).__name__}, expected a state dict")
        sd = {k: v.detach().cpu().float().numpy() if v.is_floating_point() else v.cpu().numpy()
              for k, v in obj.items() if hasattr(v, "detach")}
    return {k: np.asarray(v) for k, v in sd.items()}
