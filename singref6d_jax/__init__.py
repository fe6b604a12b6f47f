"""SingRef6D-JAX: monocular novel-object 6D pose estimation from a single RGB reference.

Public face (see README): geometry and pose solving (:mod:`singref6d_jax.geometry`,
:mod:`singref6d_jax.pose`), synthetic data (:mod:`singref6d_jax.data.synthetic`), matchers
(:mod:`singref6d_jax.matching`), the models (:mod:`singref6d_jax.models`) and the pipeline.
"""

__version__ = "0.1.0"
