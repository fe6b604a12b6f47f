""":class:`ModelSpec`, what a model factory gives the trainer (:mod:`.models` builds
SingRef6D's, :mod:`.standin` the smoke-test stand-in; both import it from here)."""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, Mapping

__all__ = ["ModelSpec"]


@dataclasses.dataclass(frozen=True, eq=False)
class ModelSpec:
    """A model for the trainer.

    Attributes:
      apply: ``apply(params, rgb uint8 [B, H, W, 3]) -> depth float32 [B, H, W]`` metres.
      params: full nested-dict parameter tree (``{"depth": ..., "scaler": ...}``).
      trainable: filter on ``"/"`` paths (callable or regex), ``None`` = the ``scaler``
        subtree. name: for logs. config: JSON-able model config for the exported sidecar.
    """
    apply: Callable
    params: Mapping
    trainable: Any = None
    name: str = "model"
    config: Mapping = dataclasses.field(default_factory=dict)
