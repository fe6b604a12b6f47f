"""The small model configurations of the test suite (one of each, shared by every test file).

* :data:`TINY_DAV2`: a metric Depth-Anything-V2 of 4 blocks, width 48, head width 16, network
  input 56 px (``max_depth`` 10 m) -- seconds to compile on 2 CPU cores; random weights.
* :data:`TINY_SCALER`: narrow token scalers for :data:`TINY_DAV2` (``token_dim`` 32).
* :data:`TINY_LOFTR`: LoFTR with widths 16/24/32, one self/cross pair of 2 heads, 64 slots.
* :data:`FAST_VERIFY`: the dense check of every hypothesis without the geometric hypotheses
  and the local search with its pattern search
  (``verify.VerifyConfig(geometric=0, perturb_top=0, climb_rounds=0)``), for tests of what
  surrounds the pose stage (evaluation bookkeeping, pipeline composition with random
  weights): those stages are most of the verified stage's compile and run time, and
  ``tests/test_verify.py`` and the default-config pipeline, demo and CLI tests cover them.
* :data:`SMALL_LOFTR`: the reduced-width LoFTR architecture of the kornia parity tests
  (``initial_dim`` 32, ``block_dims`` 32/48/64, the released transformer depths); the
  matching kornia config is :func:`testing.references.kornia_loftr_config` with
  ``small=True``, built from these widths.

* :func:`small_pose_stage`: a ``PipelineConfig`` with its pose stage on 64 x 64 crops and
  :data:`FAST_VERIFY`, for tests of the plumbing around a loaded pipeline (the PointDSC
  command lines and demo): none of the suite's ``pose-256`` programs is compiled.

Tests derive variants with ``.replace(...)`` / ``dataclasses.replace`` (e.g. a relative head,
a threshold of 0) rather than declaring new configs.
"""

from __future__ import annotations

from singref6d_jax.models import depth_anything as dav2
from singref6d_jax.models.loftr.loftr import LoFTRConfig
from singref6d_jax.models.token_scaler import TokenScalerConfig
from singref6d_jax.verify import VerifyConfig

__all__ = ["TINY_DAV2", "TINY_SCALER", "TINY_LOFTR", "SMALL_LOFTR", "FAST_VERIFY",
           "small_pose_stage"]

TINY_DAV2 = dav2.get_config("vits", metric=True, max_depth=10.0, depth=4, layer_idx=(0, 1, 2, 3),
                            embed_dim=48, num_heads=2, features=16, out_channels=(8, 16, 32, 48),
                            input_size=56)

TINY_SCALER = TokenScalerConfig(token_dim=32, attn_heads=4, attn_hidden=16, incep_hidden=16,
                                incep_band_kernel=5)

TINY_LOFTR = LoFTRConfig(initial_dim=16, block_dims=(16, 24, 32), coarse_nhead=2,
                         coarse_layers=("self", "cross"), fine_nhead=2, num_slots=64)

SMALL_LOFTR = LoFTRConfig(initial_dim=32, block_dims=(32, 48, 64))

FAST_VERIFY = VerifyConfig(geometric=0, perturb_top=0, climb_rounds=0)


def small_pose_stage(config, crop_size: int = 64):
    """``config`` (a ``PipelineConfig``, e.g. what a command line loaded) with the ROI crops
    ``crop_size`` x ``crop_size`` pixels and the dense check :data:`FAST_VERIFY` (no
    verification stays none); every other field, the registration and its weights' config
    included, as given."""
    return config.replace(crop_size=crop_size,
                          verify=None if config.verify is None else FAST_VERIFY)
