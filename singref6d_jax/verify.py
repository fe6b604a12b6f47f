"""Dense verification of pose hypotheses with the two views' depth and masks (plain ``jnp``).

Beyond the paper: RANSAC ranks hypotheses by how many *matches* agree, and a few correct
matches among many wrong ones (large viewpoint gaps) lose to a wrong consensus. With metric
depth on both sides every hypothesis ``T_q2r`` can be checked against the images
themselves: the query object's 3-D points (back-projected from the query crop depth inside
its mask, a fixed-size subsample), moved into the reference camera by ``T_q2r`` and
projected, must land

* inside the reference mask (outside it is a silhouette violation),
* at the reference depth within a tolerance (relative to the object's size): *consistent*,
* and never in front of the visible surface (a free-space violation); points behind it
  are occluded in that view and count neither way;

and symmetrically the reference points under ``inv(T_q2r)`` in the query. Shape alone
cannot tell a turned cylinder or box from the right pose, so the intensities of the
consistent points are compared too (normalised cross-correlation of the blurred gray
images, blind to gain and offset). The score of a direction is
``(consistent - violation_weight * violating) * max(ncc, 0) ** ncc_power`` (fractions of its
points); the pose's confidence is the mean over both directions, clipped to [0, 1].

Hypotheses also come from the two point clouds alone (:func:`geometric_hypotheses`): a fixed
near-uniform grid of rotations (super-Fibonacci spirals, Alexa 2022) with the two views'
estimated object centres aligned and a few short-reach coarse ICP steps, ranked by the shape
part of the score; the best few are refined by trimmed point-to-point ICP. They let a pair
with too few correct matches still get a pose, which must then pass the stricter
``strong_score``, or the same score over only the points the pose predicts visible in the
other view (``visible_score``, with a floor ``min_visible`` on that fraction). A view sees
the half of the object facing its camera, so the centroid of its points lies in front of
the object's centre; at large viewpoint gaps the two views see different halves, and
aligning the plain centroids puts the right rotation off by a fifth of the object size,
where ICP drags the partially overlapping surfaces onto each other (a wrong basin). Each
centroid is therefore moved away from its camera along the ray through it
(``center_push``) before the centres are aligned.

A local search finishes the ranking (:func:`perturbation_rotations`): the best few
candidates are turned by small rotations (about each axis of the reference camera through
the reference object's centroid, both signs, a few angles) and each is re-aligned by ICP.
ICP from a grid rotation stops in the basin it started in, often 5-15 degrees off, where
the texture does not agree yet; the perturbed copies reach the neighbouring basins, and the
dense score (now with the texture) picks among them. Last, the best candidates of the whole
pool climb the dense score itself (:func:`climb`, a pattern search over small turns and
shifts with shrinking steps): at large gaps ICP aligns surfaces that overlap only in part,
while the score is what decides acceptance. The search scores its own sample of points, and
a climbed pose is accepted only by the score on a third, larger sample (``check_points``):
the search lifts wrong poses too, and the pool's ranking, which picks the best of many noisy
scores, biases the winner's score on the first sample upwards (on a fresh sample many wrong
winners lose a third of their score or more; right ones keep theirs).

Everything is static-shaped and unbatched (``vmap`` for batches), jit-compiled with the
rest of the pose stage. Used through :func:`make_verifier` by
:func:`singref6d_jax.correspondence.pose_from_matches`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import lru_cache
from typing import NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from singref6d_jax.geometry import backproject_points, project, se3, se3_inverse, transform_points
from singref6d_jax.pose import Verifier, depth_aware_threshold, weighted_procrustes
from singref6d_jax.roi import nearest_pixels, sample_nearest, take_nearest

__all__ = ["VerifyConfig", "View", "object_points", "consistency", "rotation_grid",
           "perturbation_rotations", "geometric_hypotheses", "icp", "make_verifier",
           "THRESHOLDS", "split_thresholds"]


@dataclass(frozen=True)
class VerifyConfig:
    """Static settings of the dense check (hashable).

    num_points: object points sampled (without replacement) inside each mask.
    depth_tolerance: |z_projected - z_observed| below this fraction of the object size
      (twice the largest distance of the sampled points from their centroid, the larger of
      the two views) is consistent; ``min_tolerance`` (metres) is the floor.
    violation_weight: weight of silhouette / free-space violations in the score.
    min_score: a pose whose confidence is below this is rejected
      (``rejected_by_verification``).
    strong_score: a candidate without enough match support (e.g. a geometric hypothesis)
      is accepted only with at least this confidence, or by the visible-point test below.
    visible_score: a second way for such a candidate to pass (``None`` = off): the score
      with each direction's consistent and violating fractions divided by the fraction of
      its points the pose predicts visible in the other view (consistent + violating;
      occluded points count in neither), at least this, while that predicted-visible
      fraction is at least ``min_visible`` in both directions (and the confidence at least
      ``min_score``). At large viewpoint gaps most points of each view are occluded in the
      other, so the plain fractions of a right pose stay small although the points it
      does predict visible agree (the poses this gains at Z 90° of the viewpoint-gap
      preset: confidence 0.20-0.23, below ``strong_score``, normalised 0.34-0.40); the
      wrong unsupported candidates of the default synthetic set reach 0.22 normalised.
    min_visible: the floor on the predicted-visible fraction (both directions) for the
      ``visible_score`` test, so that a pose predicting a sliver of overlap cannot pass it.
    match_weight: the ranking adds this times the candidate's match inlier fraction.
    photometric: with the views' gray images, each direction's score is multiplied by
      ``max(ncc, 0) ** ncc_power``, the normalised cross-correlation of the intensities over
      its consistent points (the images box-blurred over ``blur`` pixels first, which
      tolerates a pixel or two of misalignment; NCC ignores gain and offset changes between
      the views). Shape alone cannot tell a turned cylinder or box from the right pose; its
      texture can. (Subtracting a wide blur to remove shading was tried: it separated turned
      cylinders better in isolation but lowered AR on the viewpoint-gap preset.)
    geometric: number of rotations in the grid of geometric hypotheses (0 = none).
    geometric_keep: how many of them (best by score) are refined and become candidates.
    geometric_icp_iters: ICP iterations refining each kept geometric hypothesis.
    center_push: the geometric hypotheses align the two views' estimated object centres:
      each view's visible-point centroid moved away from its camera, along the ray through
      it, by this fraction of the object size (0 = the plain centroids). The visible
      surface is the half facing the camera, so its centroid lies in front of the object's
      centre; at large viewpoint gaps the two views see different halves and the plain
      centroids are off by 0.13-0.21 of the size at 60-90° (4-7 depth tolerances), while 0.2
      brings them within 0.03-0.05 at every gap of the viewpoint-gap preset.
    coarse_icp_iters: ICP steps (on a 64-point subsample) polishing every grid rotation
      before the coarse ranking; each step drops pairs farther apart than
      ``coarse_icp_dist`` depth tolerances. With well-placed centres, more and longer-reach
      steps drag partially overlapping surfaces onto each other (a wrong basin) more often
      than they help.
    icp_iters: ICP iterations on every candidate (0 = none, the default: measured on the
      viewpoint-gap preset it did not raise AR); the unrefined candidates stay in the pool,
      so refinement can only add options.
    perturb_top: local search: this many of the best candidates (after the first ranking)
      are perturbed (0 = no local search).
    perturb_angles: the perturbation angles (degrees, each > 0): every candidate is turned
      by each angle about each axis of the reference camera, both signs, through the
      reference object's centroid (``6 * len(perturb_angles)`` copies), then re-aligned by
      ``perturb_icp_iters`` ICP iterations; the copies join the candidate pool.
    perturb_icp_iters: ICP iterations on each perturbed copy.
    climb_top: how many of the best candidates of the whole pool (after the local search)
      the pattern search below starts from.
    climb_rounds: rounds of a pattern search on the dense score that ends the local search
      (0 = off): each of the ``climb_top`` best candidates is turned by
      ``+-climb_angle`` degrees about each axis of the reference camera through the
      reference object's centroid and shifted by ``+-climb_shift`` of the object size along
      each axis (12 neighbours); the best neighbour is kept when it scores higher, otherwise
      both steps are halved. ICP aligns surfaces, which at large viewpoint gaps overlap only
      in part and pull the pose off; the search climbs the score that decides acceptance.
      The climbed poses join the pool.
    climb_angle, climb_shift: the first steps of the pattern search.
    check_points: the climbed poses are accepted by the score on a fresh sample of this many
      object points per view (independent of the ranking's and the search's samples).
    climb_score, climb_visible: a climbed pose passes (with or without match support; the
      ``strong_score`` and visible-point tests do not apply to it) only when, on that fresh
      sample, its confidence is at least ``climb_score`` and its visible-normalised score
      (as for ``visible_score``) at least ``climb_visible``. Right poses at large gaps
      score low but agree where they predict the other view sees the object; the wrong
      winners of the viewpoint-gap preset (seeds 0 and 1) and of the default synthetic set,
      replayed with every climbed pose accepted, reach 0.25 fresh confidence but at most
      0.27 visible-normalised.
    depth_error_gain: with a stated relative depth error ``e`` (``make_verifier``'s
      ``depth_error``; 0 for exact depth), the depth tolerance becomes
      ``sqrt(tol² + (depth_error_gain * e * z)²)`` with ``z`` the mean depth of the query's
      object points (:func:`singref6d_jax.pose.depth_aware_threshold`): two predicted depth
      maps of the same surface disagree by about their error times the distance.
    depth_error_min_score: with a stated depth error (``e > 0``) this replaces ``min_score``
      (``None``: ``min_score`` there too). It decides the poses with match support: those
      without it need ``strong_score``, the visible-point test or the climbed poses' fresh
      sample, all stricter. Predicted depth bends and rescales each view's surface, so the
      dense score of a right pose falls (the per-view scale error alone moves the two
      surfaces apart by about ``2 e z``): on the viewpoint-gap preset with ASIFT matches and
      typical error, right poses with tens to hundreds of matches scored below 0.12 and
      were rejected (``benchmarks/RESULTS.md``, "ASIFT").

    The defaults of ``min_score``, ``strong_score`` and the local search were chosen on the
    viewpoint-gap preset (``benchmarks/RESULTS.md``, issue #13) as the largest AR at large
    gaps with at most 2 % false-valid poses; those of ``visible_score`` and ``min_visible``
    as the most right poses at 60-90° with no false-valid pose on the viewpoint-gap preset
    (seeds 0 and 1) and the default synthetic set (0.26 gains one more seed-0 pose but makes
    one seed-1 pose false-valid); those of ``center_push``, ``coarse_icp_iters``
    and ``coarse_icp_dist`` (before: plain centroids, 3 steps, 10 tolerances) as the most
    grid candidates within 15-30 degrees of the truth after the coarse ranking at 60-90
    degrees, then checked for AR and false-valid poses on both synthetic sets; those of the
    pattern search (``climb_*``, ``check_points``) from an offline replay of the pose stage
    on both synthetic sets (viewpoint-gap seeds 0 and 1). Accepted by the first sample's
    confidence instead, climbed poses needed 0.31 to keep both seeds free of false-valid
    poses (0.27 left two on seed 1, at 0.28 and 0.30); with the fresh-sample test
    X 90° has 5 and 7 valid pairs of 12 (seeds 0 and 1; before 3 and 4) and Z 90° 11 and 10
    (before 8 and 10), none false-valid. At X 90° the
    true pose itself scores 0.17-0.49 for the boxes and 0.24-0.35 for the cylinders
    (normalised by the visible fraction 0.24-0.71): candidates 10-15° off score far less,
    which is what the search recovers.
    """
    num_points: int = 256
    depth_tolerance: float = 0.03
    min_tolerance: float = 0.002
    violation_weight: float = 1.0
    min_score: float = 0.12
    strong_score: float = 0.25
    visible_score: Optional[float] = 0.28
    min_visible: float = 0.3
    match_weight: float = 0.25
    photometric: bool = True
    blur: int = 5
    ncc_power: float = 2.0
    geometric: int = 1024
    geometric_keep: int = 32
    geometric_icp_iters: int = 10
    center_push: float = 0.2
    coarse_icp_iters: int = 2
    coarse_icp_dist: float = 5.0
    icp_iters: int = 0
    perturb_top: int = 8
    perturb_angles: tuple = (5.0, 10.0, 20.0)
    perturb_icp_iters: int = 5
    climb_top: int = 48
    climb_rounds: int = 10
    climb_angle: float = 4.0
    climb_shift: float = 0.04
    check_points: int = 1024
    climb_score: float = 0.18
    climb_visible: float = 0.35
    depth_error_gain: float = 0.5
    depth_error_min_score: Optional[float] = 0.08

    def __post_init__(self):
        if self.num_points < 8:
            raise ValueError(f"num_points: got {self.num_points}, expected >= 8")
        for name in ("depth_tolerance", "min_tolerance"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: got {getattr(self, name)}, expected > 0")
        for name in ("min_score", "strong_score"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name}: got {getattr(self, name)}, expected a value in [0, 1]")
        if self.visible_score is not None and not 0.0 < self.visible_score <= 1.0:
            raise ValueError(f"visible_score: got {self.visible_score}, expected a value in "
                             "(0, 1] or None (off)")
        if not 0.0 < self.min_visible <= 1.0:
            raise ValueError(f"min_visible: got {self.min_visible}, expected a fraction in (0, 1]")
        if self.geometric < 0 or self.icp_iters < 0:
            raise ValueError(f"geometric / icp_iters: got {self.geometric} / {self.icp_iters}, "
                             "expected >= 0")
        if self.geometric and not 1 <= self.geometric_keep <= self.geometric:
            raise ValueError(f"geometric_keep: got {self.geometric_keep}, expected 1.."
                             f"{self.geometric}")
        if not 0.0 <= self.center_push <= 1.0:
            raise ValueError(f"center_push: got {self.center_push}, expected a fraction of the "
                             "object size in [0, 1]")
        if self.coarse_icp_iters < 0:
            raise ValueError(f"coarse_icp_iters: got {self.coarse_icp_iters}, expected >= 0")
        if not self.coarse_icp_dist > 0:
            raise ValueError(f"coarse_icp_dist: got {self.coarse_icp_dist}, expected > 0 "
                             "(depth tolerances)")
        if self.perturb_top < 0 or self.perturb_icp_iters < 0:
            raise ValueError(f"perturb_top / perturb_icp_iters: got {self.perturb_top} / "
                             f"{self.perturb_icp_iters}, expected >= 0")
        angles = self.perturb_angles
        if (not isinstance(angles, tuple)
                or not all(isinstance(a, (int, float)) and 0 < a < 180 for a in angles)):
            raise ValueError(f"perturb_angles: got {angles!r}, expected a tuple of angles in "
                             "degrees in (0, 180)")
        if self.climb_top < 0:
            raise ValueError(f"climb_top: got {self.climb_top}, expected >= 0")
        if self.climb_rounds < 0:
            raise ValueError(f"climb_rounds: got {self.climb_rounds}, expected >= 0 (0 = off)")
        if not 0.0 <= self.climb_score <= 1.0:
            raise ValueError(f"climb_score: got {self.climb_score}, expected a value in [0, 1]")
        if not 0.0 <= self.climb_visible <= 1.0:
            raise ValueError(f"climb_visible: got {self.climb_visible}, expected a value in "
                             "[0, 1]")
        if self.depth_error_min_score is not None and not 0.0 <= self.depth_error_min_score <= 1.0:
            raise ValueError(f"depth_error_min_score: got {self.depth_error_min_score}, expected a "
                             "value in [0, 1] or None (min_score under depth error too)")
        if not self.depth_error_gain >= 0:
            raise ValueError(f"depth_error_gain: got {self.depth_error_gain}, expected >= 0")
        if self.check_points < 8:
            raise ValueError(f"check_points: got {self.check_points}, expected >= 8")
        if not 0 < self.climb_angle < 90:
            raise ValueError(f"climb_angle: got {self.climb_angle}, expected degrees in (0, 90)")
        if not 0 < self.climb_shift < 1:
            raise ValueError(f"climb_shift: got {self.climb_shift}, expected a fraction of the "
                             "object size in (0, 1)")
        if self.perturb_top and not angles:
            raise ValueError("perturb_angles: got (), expected at least one angle with "
                             f"perturb_top={self.perturb_top} (perturb_top=0 turns the local "
                             "search off)")


# the acceptance thresholds: compared with scores only, so a compiled pose stage can take
# them as values (``split_thresholds``) and serve every setting of them
THRESHOLDS = ("min_score", "strong_score", "visible_score", "min_visible", "climb_score",
              "climb_visible", "depth_error_min_score")


def split_thresholds(cfg: VerifyConfig) -> tuple:
    """``(program, thresholds)``: ``cfg`` with its acceptance thresholds (:data:`THRESHOLDS`)
    at fixed values -- the part that shapes a compiled program -- and those thresholds as
    float32 scalars, to pass to it as arguments (``make_verifier(..., thresholds=...)``).
    Configurations that differ only in thresholds then share one compiled program, with
    the same results as their own (the scores are compared with the same float32 values).
    ``visible_score=None`` (the visible-point test off) changes the program and stays in it."""
    names = [n for n in THRESHOLDS if getattr(cfg, n) is not None]
    program = dataclasses.replace(cfg, **{n: 0.5 for n in names})
    return program, {n: np.float32(getattr(cfg, n)) for n in names}


class View(NamedTuple):
    """One view of the object: depth ``[h, w]`` metres (0 invalid), mask ``[h, w]`` bool,
    K ``[3, 3]`` (of this image: the crop's intrinsics for a crop), and optionally gray
    ``[h, w]`` (any linear intensity scale) for the photometric part of the check."""
    depth: jax.Array
    mask: jax.Array
    K: jax.Array
    gray: Optional[jax.Array] = None


def _texture(view: View, blur: int):
    """The view's gray image box-blurred over ``blur`` x ``blur`` pixels (so a near-correct
    pose, off by a pixel or two, still correlates)."""
    g = jnp.asarray(view.gray, jnp.float32)
    if blur <= 1:
        return g
    return jax.lax.reduce_window(g, 0.0, jax.lax.add, (blur, blur), (1, 1), "SAME") / (blur * blur)


def object_points(key, view: View, num: int):
    """``num`` random pixels inside the mask with valid depth, back-projected:
    ``(points [num, 3], ok [num], uv [num, 2])`` (``ok`` False for padding when the mask has
    fewer)."""
    h, w = view.mask.shape
    good = (view.mask & (view.depth > 0) & jnp.isfinite(view.depth)).ravel()
    pri = jax.random.uniform(key, (h * w,)) + 2.0 * good
    val, idx = jax.lax.top_k(pri, num)
    ok = val >= 2.0
    rows, cols = idx // w, idx % w
    uv = jnp.stack([cols, rows], -1).astype(jnp.float32)
    z = jnp.where(ok, view.depth.ravel()[idx], 0.0)
    return backproject_points(uv, z, view.K), ok, uv


def _centroid(p, ok):
    """Mean of the points ``p`` ``[M, 3]`` where ``ok`` ``[M]`` (the origin when none)."""
    return jnp.sum(jnp.where(ok[:, None], p, 0.0), 0) / jnp.maximum(jnp.sum(ok), 1)


def _size(p, ok):
    mu = _centroid(p, ok)
    return 2.0 * jnp.max(jnp.where(ok, jnp.linalg.norm(p - mu, axis=-1), 0.0))


def _center(p, ok, push):
    """Estimated object centre of one view: the centroid of its visible points ``p``
    ``[M, 3]`` (camera frame) moved by ``push`` (metres) away from the camera along the ray
    through it."""
    c = _centroid(p, ok)
    return c + push * c / jnp.maximum(jnp.linalg.norm(c), 1e-9)


def _ncc(a, b, w):
    """Normalised cross-correlation of ``a`` and ``b`` (``[K, M]``) over the points ``w``
    (``[K, M]`` bool), per row; 0 with fewer than 8 points or no contrast."""
    wf = w.astype(jnp.float32)
    n = jnp.sum(wf, -1, keepdims=True)
    ns = jnp.maximum(n, 1.0)
    ma = jnp.sum(a * wf, -1, keepdims=True) / ns
    mb = jnp.sum(b * wf, -1, keepdims=True) / ns
    da, db = (a - ma) * wf, (b - mb) * wf
    va, vb = jnp.sum(da * da, -1), jnp.sum(db * db, -1)
    c = jnp.sum(da * db, -1) / jnp.sqrt(jnp.maximum(va * vb, 1e-12))
    return jnp.where((n[:, 0] >= 8) & (va > 1e-8) & (vb > 1e-8), c, 0.0)


def consistency(T_a2b, pts_a, ok_a, view_b: View, tol, gray_a=None, gray_b=None):
    """Check points ``pts_a`` (``[M, 3]``, frame a) moved by ``T_a2b`` (``[K, 4, 4]``) and
    projected into ``view_b``.

    Returns ``(consistent [K], violating [K], ncc [K])``: the fractions of the points at the
    observed depth within ``tol`` and of those outside the mask or in front of the visible
    surface, and (given the points' intensities ``gray_a`` ``[M]`` and the image ``gray_b``
    ``[h, w]``) the normalised cross-correlation of the intensities over the consistent
    points (1 without gray images)."""
    hw = tuple(view_b.mask.shape)
    for name, img in (("view_b.depth", view_b.depth), ("gray_b", gray_b)):
        if img is not None and tuple(img.shape) != hw:
            raise ValueError(f"{name}: got shape {tuple(img.shape)}, expected the mask's {hw}")
    p = transform_points(T_a2b, pts_a[None])                                # [K, M, 3]
    uv, z = project(p, view_b.K)
    px = nearest_pixels(view_b.mask.shape, uv[..., 0], uv[..., 1])      # one index, 2-3 images
    m = take_nearest(view_b.mask, *px)
    d = take_nearest(view_b.depth, *px)
    front = z > 1e-6
    has_d = d > 0
    ok = ok_a[None]
    good = ok & front & m & has_d & (jnp.abs(z - d) < tol)
    bad = ok & (~front | ~m | (has_d & (z < d - tol)))
    n = jnp.maximum(jnp.sum(ok_a), 1).astype(jnp.float32)
    if gray_a is None:
        ncc = jnp.ones(good.shape[:1], jnp.float32)
    else:
        g = take_nearest(gray_b, *px)
        ncc = _ncc(jnp.broadcast_to(gray_a[None], g.shape), g, good)
    return jnp.sum(good, -1) / n, jnp.sum(bad, -1) / n, ncc


@lru_cache(maxsize=None)
def rotation_grid(n: int) -> np.ndarray:
    """``[n, 3, 3]`` float32 rotations spread near-uniformly over SO(3): super-Fibonacci
    spiral quaternions (M. Alexa, "Super-Fibonacci Spirals", CVPR 2022)."""
    phi, psi = np.sqrt(2.0), 1.533751168755204288118041
    s = np.arange(n, dtype=np.float64) + 0.5
    r, R = np.sqrt(s / n), np.sqrt(1.0 - s / n)
    a, b = 2 * np.pi * s / phi, 2 * np.pi * s / psi
    x, y, z, w = r * np.sin(a), r * np.cos(a), R * np.sin(b), R * np.cos(b)
    rot = np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)
    return rot.reshape(n, 3, 3).astype(np.float32)


@lru_cache(maxsize=None)
def perturbation_rotations(angles: tuple) -> np.ndarray:
    """``[6 * len(angles), 3, 3]`` float32 rotations by each angle (degrees) about the x, y
    and z axes, both signs (the local search of :class:`VerifyConfig`)."""
    out = []
    for a in angles:
        for axis in range(3):
            for sign in (1.0, -1.0):
                th = np.radians(a) * sign
                c, s = np.cos(th), np.sin(th)
                i, j = (axis + 1) % 3, (axis + 2) % 3
                R = np.eye(3)
                R[i, i], R[i, j], R[j, i], R[j, j] = c, -s, s, c
                out.append(R)
    return np.asarray(out, np.float32).reshape(-1, 3, 3)


def _nearest(p, dst, ok_d):
    """Brute-force nearest neighbours of ``p`` ``[K, M, 3]`` among the points ``dst``
    ``[N, 3]`` where ``ok_d`` ``[N]``: ``(index [K, M] int32, squared distance [K, M])``, the
    first index on ties; ``(0, inf)`` when no point is ``ok_d``.

    A running minimum over the ``N`` candidates, each step elementwise on ``[K, M]``: the
    ``[K, M, N]`` distance array of one matrix product and an argmin over its last axis took
    several times as long on a CPU (the perturbed candidates' ICP, ``K`` = 144, ``M`` = ``N``
    = 256, was most of the default pose stage's run time)."""
    pp = jnp.sum(p * p, -1)
    dd = jnp.where(ok_d, jnp.sum(dst * dst, -1), jnp.inf)

    def step(n, carry):
        best, idx = carry
        d2 = pp + dd[n] - 2.0 * (p[..., 0] * dst[n, 0] + p[..., 1] * dst[n, 1]
                                 + p[..., 2] * dst[n, 2])
        closer = d2 < best
        return jnp.where(closer, d2, best), jnp.where(closer, n, idx)

    init = (jnp.full(pp.shape, jnp.inf, jnp.float32), jnp.zeros(pp.shape, jnp.int32))
    best, idx = jax.lax.fori_loop(0, dst.shape[0], step, init, unroll=8)
    return idx, best


def icp(T, src, ok_s, dst, ok_d, *, iters: int, max_dist):
    """Trimmed point-to-point ICP of ``src`` onto ``dst`` (``[M, 3]`` each) from each of
    ``T`` ``[K, 4, 4]``; pairs farther than ``max_dist`` are dropped. Returns ``[K, 4, 4]``."""
    def step(_, T):
        p = transform_points(T, src[None])                                  # [K, M, 3]
        nn, dmin = _nearest(p, dst, ok_d)                                   # [K, M]
        wgt = (ok_s[None] & (dmin < max_dist * max_dist)).astype(jnp.float32)
        Tn, okn = weighted_procrustes(jnp.broadcast_to(src, p.shape), dst[nn], wgt)
        return jnp.where((okn & (jnp.sum(wgt, -1) >= 3))[:, None, None], Tn, T)

    return jax.lax.fori_loop(0, iters, step, T)


class _Side(NamedTuple):
    """One view prepared for checking: its sampled object points (camera frame), their
    validity and normalised intensity, and the view with its normalised gray image."""
    pts: jax.Array
    ok: jax.Array
    gray_pts: Optional[jax.Array]
    view: View
    gray: Optional[jax.Array]


def _side(key, view: View, cfg: VerifyConfig, num: Optional[int] = None) -> _Side:
    pts, ok, uv = object_points(key, view, cfg.num_points if num is None else num)
    if view.gray is None or not cfg.photometric:
        return _Side(pts, ok, None, view, None)
    g = _texture(view, cfg.blur)
    return _Side(pts, ok, sample_nearest(g, uv[:, 0], uv[:, 1]), view, g)


def _score(T_q2r, q: _Side, r: _Side, tol, cfg: VerifyConfig, photometric: bool = True):
    """Symmetric dense scores of query->reference poses ``[K, 4, 4]``: ``(score [K],
    visible_score [K], min_visible [K])``. ``score``: per direction ``(consistent -
    violation_weight * violating) * max(ncc, 0) ** ncc_power``, averaged (without the NCC
    factor for ``photometric=False``); ``visible_score``: the same average with each
    direction's value divided by its predicted-visible fraction (consistent + violating);
    ``min_visible``: the smaller of the two predicted-visible fractions."""
    gq, gr = (q.gray_pts, r.gray_pts) if photometric else (None, None)
    g1, b1, c1 = consistency(T_q2r, q.pts, q.ok, r.view, tol, gq, r.gray)
    g2, b2, c2 = consistency(se3_inverse(T_q2r), r.pts, r.ok, q.view, tol, gr, q.gray)
    w, e = cfg.violation_weight, cfg.ncc_power
    s1, s2 = (g1 - w * b1) * jnp.maximum(c1, 0.0) ** e, (g2 - w * b2) * jnp.maximum(c2, 0.0) ** e
    score = 0.5 * (s1 + s2)
    v1, v2 = g1 + b1, g2 + b2
    vis = 0.5 * (s1 / jnp.maximum(v1, 1e-6) + s2 / jnp.maximum(v2, 1e-6))
    return score, vis, jnp.minimum(v1, v2)


def geometric_hypotheses(q: _Side, r: _Side, tol, size, cfg: VerifyConfig):
    """``[geometric_keep, 4, 4]`` query->reference poses from the two views alone: every
    rotation of the grid with the views' estimated object centres aligned (``center_push``),
    each polished by ``coarse_icp_iters`` ICP steps on a subsample, ranked by the shape part
    of the dense score with a loose tolerance; the best ``geometric_keep`` are refined by
    ICP on all points and returned."""
    R = jnp.asarray(rotation_grid(cfg.geometric))
    push = cfg.center_push * size
    cq, cr = _center(q.pts, q.ok, push), _center(r.pts, r.ok, push)
    T = se3(R, cr[None] - jnp.einsum("gij,j->gi", R, cq))
    # the sampled points are in random order, so the first ones are a random subsample
    n = min(64, cfg.num_points)
    T = icp(T, q.pts[:n], q.ok[:n], r.pts[:n], r.ok[:n], iters=cfg.coarse_icp_iters,
            max_dist=cfg.coarse_icp_dist * tol)
    # shape only: the texture cannot agree before ICP has aligned the surfaces; the final
    # ranking (with the photometric term) happens after the candidates' refinement
    score = _score(T, q, r, 3.0 * tol, cfg, photometric=False)[0]
    _, idx = jax.lax.top_k(score, cfg.geometric_keep)
    T = T[idx]
    return icp(T, q.pts, q.ok, r.pts, r.ok, iters=cfg.geometric_icp_iters, max_dist=3.0 * tol)


# the generators of rotations about the x, y and z axes ([3, 3, 3])
_AXES = np.stack([np.cross(np.eye(3), e) for e in np.eye(3)]).astype(np.float32)


def climb(T, q: _Side, r: _Side, tol, size, cfg: VerifyConfig):
    """Pattern search on the dense score from each of ``T`` (``[n, 4, 4]``, query ->
    reference): ``cfg.climb_rounds`` rounds over the 12 neighbours of the current pose
    (turns by the angle step about the reference camera's axes through the reference
    object's centroid, shifts by the translation step along them); a better neighbour is
    taken, otherwise both steps halve. Returns ``[n, 4, 4]``."""
    c = _centroid(r.pts, r.ok)
    K = jnp.asarray(_AXES)                                                  # [3, 3, 3]
    K2 = jnp.einsum("aij,ajk->aik", K, K)
    sign = jnp.asarray([1.0, -1.0], jnp.float32)
    eye3 = jnp.eye(3, dtype=jnp.float32)

    def neighbours(T, a, t):                                     # -> [n, 12, 4, 4]
        th = a[:, None, None] * sign[None, None, :]                          # [n, 1, 2]
        th = jnp.broadcast_to(th, (a.shape[0], 3, 2))
        R = (eye3 + jnp.sin(th)[..., None, None] * K[None, :, None]
             + (1.0 - jnp.cos(th))[..., None, None] * K2[None, :, None])     # [n, 3, 2, 3, 3]
        R = R.reshape(-1, 6, 3, 3)
        turn = se3(R, c - jnp.einsum("npij,j->npi", R, c))
        d = (t[:, None, None, None] * sign[None, None, :, None]
             * eye3[None, :, None, :]).reshape(-1, 6, 3)                     # [n, 6, 3]
        shift = se3(jnp.broadcast_to(eye3, d.shape[:2] + (3, 3)), d)
        D = jnp.concatenate([turn, shift], 1)                                # [n, 12, 4, 4]
        return jnp.einsum("nkij,njl->nkil", D, T)

    def score(T):
        return _score(T.reshape(-1, 4, 4), q, r, tol, cfg)[0].reshape(T.shape[:-2])

    def step(_, carry):
        T, s, a, t = carry
        N = neighbours(T, a, t)
        sN = score(N)                                                        # [n, 12]
        j = jnp.argmax(sN, 1)
        best = jnp.take_along_axis(sN, j[:, None], 1)[:, 0]
        up = best > s
        Tn = jnp.take_along_axis(N, j[:, None, None, None], 1)[:, 0]
        return (jnp.where(up[:, None, None], Tn, T), jnp.where(up, best, s),
                jnp.where(up, a, 0.5 * a), jnp.where(up, t, 0.5 * t))

    n = T.shape[0]
    a0 = jnp.full((n,), np.radians(cfg.climb_angle), jnp.float32)
    t0 = jnp.full((n,), cfg.climb_shift, jnp.float32) * size
    T, *_ = jax.lax.fori_loop(0, cfg.climb_rounds, step, (T, score(T[:, None])[:, 0], a0, t0))
    return T


def _enough(q: _Side, r: _Side) -> jax.Array:
    """Whether both samples hold enough object points (8) for a score to mean anything."""
    return (jnp.sum(q.ok) >= 8) & (jnp.sum(r.ok) >= 8)


def make_verifier(key, view_q: View, view_r: View, cfg: VerifyConfig,
                  thresholds: Optional[dict] = None, depth_error: float = 0.0) -> Verifier:
    """A :class:`~singref6d_jax.pose.Verifier` of query->reference poses for one pair.

    ``thresholds``: the acceptance thresholds as (possibly traced) float32 scalars, keyed by
    name (the second value of :func:`split_thresholds`), instead of ``cfg``'s.
    ``depth_error``: the relative error of both views' depth (0 = exact; see
    ``VerifyConfig.depth_error_gain``)."""
    th = {n: getattr(cfg, n) for n in THRESHOLDS}
    if thresholds is not None:
        unknown = set(thresholds) - set(THRESHOLDS)
        if unknown:
            raise ValueError(f"thresholds: got {sorted(unknown)}, expected names among "
                             f"{THRESHOLDS}")
        for opt in ("visible_score", "depth_error_min_score"):
            if (getattr(cfg, opt) is None) != (opt not in thresholds):
                raise ValueError(f"thresholds: {opt!r} must be given exactly when "
                                 f"cfg.{opt} is not None (split_thresholds(cfg) does this)")
        th.update(thresholds)
    kq, kr = jax.random.split(key)
    q, r = _side(kq, view_q, cfg), _side(kr, view_r, cfg)
    size = jnp.maximum(_size(q.pts, q.ok), _size(r.pts, r.ok))
    tol = jnp.maximum(cfg.depth_tolerance * size, cfg.min_tolerance)
    if depth_error:
        tol = depth_aware_threshold(tol, depth_error, cfg.depth_error_gain,
                                    _centroid(q.pts, q.ok)[2])
    enough = _enough(q, r)

    floor = th["min_score"]
    if depth_error and cfg.depth_error_min_score is not None:
        floor = th["depth_error_min_score"]

    def score(T, inlier_fraction):
        c, vis, vmin = _score(T, q, r, tol, cfg)
        c = jnp.where(enough, jnp.clip(c, 0.0, 1.0), 0.0)
        accept = c >= floor
        strong = c >= th["strong_score"]
        if cfg.visible_score is not None:
            strong = strong | (enough & (vis >= th["visible_score"])
                               & (vmin >= th["min_visible"]))
        return c + cfg.match_weight * inlier_fraction, c, accept, strong & accept

    def refine(T):
        if cfg.icp_iters == 0:
            return T
        Ti = icp(T, q.pts, q.ok, r.pts, r.ok, iters=cfg.icp_iters, max_dist=3.0 * tol)
        return jnp.concatenate([T, Ti], 0)

    def perturb(T):
        # [n, 4, 4] -> [n * P, 4, 4], the P copies of each candidate contiguous
        R = jnp.asarray(perturbation_rotations(cfg.perturb_angles))          # [P, 3, 3]
        c = _centroid(r.pts, r.ok)
        D = se3(R, c[None] - jnp.einsum("pij,j->pi", R, c))     # turn about the centroid
        Tp = jnp.einsum("pij,njk->npik", D, T).reshape(-1, 4, 4)
        return icp(Tp, q.pts, q.ok, r.pts, r.ok, iters=cfg.perturb_icp_iters,
                   max_dist=3.0 * tol)

    hyp = geometric_hypotheses(q, r, tol, size, cfg) if cfg.geometric else None
    climber = check = None
    if cfg.climb_rounds:
        # the pattern search climbs the score of its own sample of points, and its results
        # are accepted by the score on a third, larger one: the pool's ranking picks the
        # best of many noisy scores of the first sample (and the search the best of its
        # own), so on either sample a wrong pose's score is biased upwards
        kq2, kr2 = jax.random.split(jax.random.fold_in(key, 2))
        qc, rc = _side(kq2, view_q, cfg), _side(kr2, view_r, cfg)
        kq3, kr3 = jax.random.split(jax.random.fold_in(key, 3))
        qf, rf = (_side(kq3, view_q, cfg, cfg.check_points),
                  _side(kr3, view_r, cfg, cfg.check_points))
        enough_f = enough & _enough(qf, rf)

        def climber(T):
            return climb(T, qc, rc, tol, size, cfg)

        def check(T):
            c, vis, _ = _score(T, qf, rf, tol, cfg)
            return enough_f & (c >= th["climb_score"]) & (vis >= th["climb_visible"])

    return Verifier(score=score, refine=refine, hypotheses=hyp,
                    perturb=perturb if cfg.perturb_top else None,
                    perturb_top=cfg.perturb_top, climb=climber,
                    climb_top=cfg.climb_top if climber is not None else 0,
                    climb_check=check)
