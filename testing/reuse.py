"""The pipeline's ``infer`` run once per distinct input, for tests of what calls it.

The CLI, the demo and the evaluation command call ``infer`` several times on identical
inputs (pair 0 in several pair lists; the demo's and the evaluation's untimed warm-up before
the timed call), and each run of the default pose stage is seconds at the suite's backend
level 0. ``infer`` is one deterministic compiled program per shape, so a repeated call's
output is the first call's: :func:`reusing` serves it again instead of running it again.
Everything around ``infer`` (argument parsing, batching, bookkeeping, files, figures) still
runs; the pipeline's own repeat-call behaviour is tested in ``tests/test_pipeline.py``.
"""
from __future__ import annotations

import hashlib

import jax
import numpy as np

__all__ = ["reusing"]


def _fingerprint(config, params, batch):
    """``config`` (hashable), the structure of ``(params, batch)`` and each leaf's dtype,
    shape and SHA-1 (typed PRNG keys by their key data)."""
    tree = (params, batch)
    leaves = []
    for a in jax.tree_util.tree_leaves(tree):
        if isinstance(a, jax.Array) and jax.dtypes.issubdtype(a.dtype, jax.dtypes.prng_key):
            a = jax.random.key_data(a)
        a = np.asarray(a)
        leaves.append((a.dtype.str, a.shape, hashlib.sha1(a.tobytes()).digest()))
    return config, jax.tree_util.tree_structure(tree), tuple(leaves)


def reusing(infer):
    """``infer(params, batch, config)`` that runs ``infer`` on inputs it has not seen and
    returns a shallow copy of the stored output for inputs it has."""
    seen = {}

    def reuse(params, batch, config):
        key = _fingerprint(config, params, batch)
        if key not in seen:
            seen[key] = infer(params, batch, config)
        return dict(seen[key])

    return reuse
