"""Neural modules (Flax Linen): Depth-Anything-V2 (:mod:`.depth_anything`, :mod:`.dinov2`,
:mod:`.dpt`, resamplers in :mod:`.resample`), the token scalers and LoFTR.

Submodules are imported explicitly (``from singref6d_jax.models import depth_anything``) so
that importing the package stays cheap.
"""
