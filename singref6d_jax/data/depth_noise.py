"""A model of the errors of monocular metric depth, to evaluate (and train) the pose stage
on depth that errs the way a predicted depth map does (NumPy, host side, seeded).

SingRef6D's depth comes from one RGB image (the paper's depth table: Abs.Rel. 3.9 % on
Toyota-Light, 8.2 % on REAL275), so each view carries its own error. The model multiplies a
view's depth ``D`` by a per-pixel factor::

    D' = D * (1 + c * scale) * (1 + smooth * f(u, v)) * (1 + noise * n(u, v))

* ``scale``: a metric scale error of the whole view (what a monocular model gets wrong most:
  how far the scene is). The query is scaled by ``1 + c * scale`` and the reference by
  ``1 - c * scale``, with ``c = +1`` or ``-1`` drawn per pair, so the two views of a pair
  disagree in scale by about ``2 * scale`` (the case a rigid method cannot absorb).
* ``smooth``: a smooth low-frequency distortion, ``f`` a sum of four random plane waves of
  1-2.5 cycles per frame (random directions and phases), normalised to ``[-1, 1]`` over
  the frame, drawn per view: it bends the object's surface and tilts its faces.
* ``noise``: independent per-pixel noise, ``n ~ N(0, 1)`` (speckle), drawn per view.

Pixels with no depth (0) stay 0; a factor is clipped at 0.05 so that depth stays positive.
Every draw comes from ``numpy.random.default_rng([seed, pair, view])``: the same pair gets
the same errors whatever the batch size or the order of evaluation.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

import numpy as np

__all__ = ["DepthNoise", "parse_depth_noise", "DEPTH_NOISE_CONDITIONS", "depth_factor",
           "corrupt_pair"]

_WAVES = 4
_CYCLES = (1.0, 2.5)


@dataclass(frozen=True)
class DepthNoise:
    """Relative magnitudes of the three error terms (fractions of the depth; see the module
    docstring): ``scale`` (per view, opposite signs in the two views of a pair), ``smooth``
    (amplitude of a smooth field) and ``noise`` (per-pixel standard deviation)."""
    scale: float = 0.0
    smooth: float = 0.0
    noise: float = 0.0

    def __post_init__(self):
        for name in ("scale", "smooth", "noise"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and 0.0 <= v < 0.5):
                raise ValueError(f"depth noise {name}: got {v!r}, expected a fraction of the "
                                 "depth in [0, 0.5)")

    @property
    def exact(self) -> bool:
        return self.scale == 0.0 and self.smooth == 0.0 and self.noise == 0.0

    def spec(self) -> str:
        """The ``scale=..,smooth=..,noise=..`` text :func:`parse_depth_noise` reads back."""
        return f"scale={self.scale:g},smooth={self.smooth:g},noise={self.noise:g}"


# the sweep of ``scripts/evaluate.py --preset depth-noise``: exact depth, then errors of the
# size the paper reports for its fine-tuned depth (typical: Abs.Rel. ~4 %, Toyota-Light) and
# worse (poor: ~8 %, REAL275)
DEPTH_NOISE_CONDITIONS = {
    "exact": DepthNoise(),
    "mild": DepthNoise(0.01, 0.01, 0.001),
    "typical": DepthNoise(0.03, 0.03, 0.003),
    "poor": DepthNoise(0.08, 0.05, 0.003),
}


def parse_depth_noise(spec) -> DepthNoise:
    """A :class:`DepthNoise` from ``"scale=0.03,smooth=0.03,noise=0.003"`` (any subset of the
    three terms, the others 0), from a condition name of :data:`DEPTH_NOISE_CONDITIONS`
    (``exact``, ``mild``, ``typical``, ``poor``), or ``None`` / ``""`` / ``"none"`` (exact
    depth). Raises ``ValueError`` naming what is wrong."""
    if spec is None or isinstance(spec, DepthNoise):
        return spec or DepthNoise()
    text = str(spec).strip()
    if text in ("", "none"):
        return DepthNoise()
    if text in DEPTH_NOISE_CONDITIONS:
        return DEPTH_NOISE_CONDITIONS[text]
    vals = {}
    for part in text.split(","):
        m = re.fullmatch(r"\s*(scale|smooth|noise)\s*=\s*([0-9.eE+-]+)\s*", part)
        if m is None:
            raise ValueError(f"--depth-noise: got {spec!r}, expected terms name=value joined by "
                             "commas with names scale, smooth, noise (e.g. "
                             "'scale=0.03,smooth=0.03,noise=0.003') or one of "
                             f"{sorted(DEPTH_NOISE_CONDITIONS)}")
        if m.group(1) in vals:
            raise ValueError(f"--depth-noise: got {spec!r}, which gives {m.group(1)} twice")
        try:
            vals[m.group(1)] = float(m.group(2))
        except ValueError:
            raise ValueError(f"--depth-noise: got {spec!r}: {m.group(2)!r} is not a number") \
                from None
    return DepthNoise(**vals)


def _smooth_field(rng: np.random.Generator, hw: tuple[int, int]) -> np.ndarray:
    """``[H, W]`` float64 in ``[-1, 1]``: four plane waves of 1-2.5 cycles per frame."""
    H, W = hw
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    u, v = u / W, v / H
    f = np.zeros((H, W))
    for _ in range(_WAVES):
        cyc = rng.uniform(*_CYCLES)
        ang = rng.uniform(0.0, 2.0 * np.pi)
        f += np.cos(2.0 * np.pi * cyc * (np.cos(ang) * u + np.sin(ang) * v)
                    + rng.uniform(0.0, 2.0 * np.pi))
    return f / max(float(np.abs(f).max()), 1e-12)


def depth_factor(model: DepthNoise, hw: tuple[int, int], *, seed: int, pair: int,
                 view: int, sign: float) -> np.ndarray:
    """The ``[H, W]`` float32 factor of one view (``view`` 0 = query, 1 = reference; ``sign``
    the pair's ``c``, the query's scale sign): ``D' = D * factor``."""
    rng = np.random.default_rng([int(seed), int(pair), int(view)])
    f = np.full(tuple(hw), 1.0 + (sign if view == 0 else -sign) * model.scale)
    sm = _smooth_field(rng, hw)            # drawn always, so the noise draw never shifts
    if model.smooth:
        f = f * (1.0 + model.smooth * sm)
    if model.noise:
        f = f * (1.0 + model.noise * rng.standard_normal(tuple(hw)))
    return np.maximum(f, 0.05).astype(np.float32)


def corrupt_pair(model: DepthNoise, query_depth: np.ndarray, ref_depth: np.ndarray, *,
                 seed: int, pair: int):
    """The depth maps a pose stage sees for one pair under ``model``.

    Args:
      query_depth, ref_depth: ``[H, W]`` metres (0 = no depth), left untouched.
      seed, pair: the draws' seed and the pair's index (one stream per pair and view).
    Returns:
      ``(query', ref', factor_query, factor_ref)``: the corrupted float32 depths (0 where the
      input is 0) and the ``[H, W]`` factors applied (for the ceiling of an evaluation).
    """
    qd, rd = np.asarray(query_depth), np.asarray(ref_depth)
    for name, d in (("query_depth", qd), ("ref_depth", rd)):
        if d.ndim != 2:
            raise ValueError(f"{name}: got shape {d.shape}, expected [H, W] metres")
    sign = 1.0 if np.random.default_rng([int(seed), int(pair), 2]).random() < 0.5 else -1.0
    fq = depth_factor(model, qd.shape, seed=seed, pair=pair, view=0, sign=sign)
    fr = depth_factor(model, rd.shape, seed=seed, pair=pair, view=1, sign=sign)
    out_q = np.where(qd > 0, qd * fq, 0.0).astype(np.float32)
    out_r = np.where(rd > 0, rd * fr, 0.0).astype(np.float32)
    return out_q, out_r, fq, fr
