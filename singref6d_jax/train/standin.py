"""A two-convolution stand-in for SingRef6D's depth model, for smoke runs and tests
without weights (``--model tiny``; ``model.name = "tiny"``). Not a depth estimator: it has
SingRefDepth's ``{"depth", "scaler"}`` parameter layout so that the trainer's freezing,
checkpoints and logs are exercised end to end in seconds on a CPU."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from singref6d_jax.train.spec import ModelSpec

__all__ = ["tiny_model"]


def tiny_model(key: jax.Array, *, features: int = 8) -> ModelSpec:
    """A two-convolution stand-in with SingRefDepth's ``{"depth", "scaler"}`` layout.

    ``depth`` (frozen): 3x3 conv (3 -> F) + ReLU, 3x3 conv (F -> F) + ReLU, 1x1 conv head,
    ``softplus + 0.3`` (metres). ``scaler`` (trainable): a zero-initialised residual 3x3 conv
    on the features and a dynamic scale ``s = Dense(mean_hw features)`` (kernel 0, bias 1),
    multiplying the depth, so the scaled model equals the frozen one at initialisation."""
    import flax.linen as nn

    class _Feat(nn.Module):
        @nn.compact
        def __call__(self, x):
            x = nn.relu(nn.Conv(features, (3, 3), name="conv1")(x))
            return nn.relu(nn.Conv(features, (3, 3), name="conv2")(x))

    class _Head(nn.Module):
        @nn.compact
        def __call__(self, f):
            return jax.nn.softplus(nn.Conv(1, (1, 1), name="out")(f)[..., 0]) + 0.3

    class _Scaler(nn.Module):
        @nn.compact
        def __call__(self, f):
            d = nn.Conv(features, (3, 3), kernel_init=nn.initializers.zeros, name="res")(f)
            s = nn.Dense(1, kernel_init=nn.initializers.zeros,
                         bias_init=nn.initializers.ones, name="dyn")(f.mean(axis=(1, 2)))
            return f + d, s[:, 0]

    feat, head, scal = _Feat(), _Head(), _Scaler()
    k1, k2, k3 = jax.random.split(key, 3)
    x0 = jnp.zeros((1, 14, 14, 3), jnp.float32)
    f0 = jnp.zeros((1, 14, 14, features), jnp.float32)
    params = {"depth": {"feat": feat.init(k1, x0)["params"],
                        "head": head.init(k2, f0)["params"]},
              "scaler": scal.init(k3, f0)["params"]}

    def apply(p, rgb):
        x = jnp.asarray(rgb, jnp.float32) / 255.0 - 0.5
        f = feat.apply({"params": p["depth"]["feat"]}, x)
        f, s = scal.apply({"params": p["scaler"]}, f)
        return head.apply({"params": p["depth"]["head"]}, f) * s[:, None, None]

    return ModelSpec(apply=apply, params=params, name="tiny",
                     config={"model": "tiny", "features": features})


