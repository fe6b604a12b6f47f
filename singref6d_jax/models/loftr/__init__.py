"""LoFTR in Flax with SingRef6D's depth-aware fusion.

``init(key, cfg)``, ``apply(params, cfg, ...)``, ``match(params, cfg, image0, image1, mask0,
mask1, depth0, depth1)`` -> :class:`~singref6d_jax.matching.padded.Matches`; weights from
the official ``.ckpt`` or kornia via :mod:`singref6d_jax.convert.loftr`.
"""
from singref6d_jax.models.loftr.loftr import (LoFTRConfig, LoFTRNet, TRACE_COUNT, apply,
                                              check_inputs, init, match)

__all__ = ["LoFTRConfig", "LoFTRNet", "TRACE_COUNT", "apply", "check_inputs", "init", "match"]
