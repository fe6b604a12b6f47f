"""SingRef6D-JAX: monocular novel-object 6D pose estimation from a single RGB reference.

Public face (see README): geometry and pose solving (:mod:`singref6d_jax.geometry`,
:mod:`singref6d_jax.pose`), synthetic data (:mod:`singref6d_jax.data.synthetic`), matchers
(:mod:`singref6d_jax.matching`), the models (:mod:`singref6d_jax.models`) and the pipeline.
"""

__version__ = "0.1.0"

__all__ = ["infer", "encode_reference", "load_params", "PipelineConfig"]


def __getattr__(name):
    # lazy: importing the package does not pull in the models
    if name in ("infer", "encode_reference", "PipelineConfig"):
        from singref6d_jax import pipeline
        return getattr(pipeline, name)
    if name == "load_params":
        from singref6d_jax.params import load_params
        return load_params
    raise AttributeError(f"module 'singref6d_jax' has no attribute {name!r}")
