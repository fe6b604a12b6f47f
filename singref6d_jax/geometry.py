"""Camera geometry and SE(3) helpers (plain ``jnp``, batched, jit-able, no Flax).

Conventions (``../shared/DESIGN.md`` §2, from the repository root):

* units are metres and radians;
* a pose ``T`` is a 4x4 float32 matrix mapping model/object coordinates to camera
  coordinates (``T_m2c``): ``p_cam = R @ p_obj + t``;
* pixel coordinates ``uv`` are ``(u, v) = (column, row)`` of the pixel *centre*
  convention used by OpenCV and BOP: pixel ``(i, j)`` (row ``i``, column ``j``) has
  ``uv = (j, i)``;
* depth is float32 metres along the optical axis (``z``), ``0`` = invalid;
* every function accepts arbitrary leading batch dimensions ``...`` (broadcast against each
  other as in NumPy).

Shape checks: every public function checks the rank and trailing dimensions of its array
arguments (and that their batch dimensions broadcast) before any arithmetic, and raises
``ValueError`` naming the argument, the shape it got and the shape it expects, e.g.
``se3_inverse(2 * eye(3))`` -> ``T: got shape (3, 3), expected [..., 4, 4]``. Shapes are
static, so the checks run once at trace time under ``jax.jit`` and cost nothing at run time.
Non-numeric or complex arrays are rejected the same way.
"""

from __future__ import annotations

import operator

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "so3_exp",
    "check_intrinsics",
    "check_rigid_pose",
    "backproject_points",
    "backproject_depth",
    "project",
    "transform_points",
    "se3",
    "se3_inverse",
    "se3_compose",
    "rotation_error",
    "translation_error",
    "compose_query_pose",
    "relative_pose",
    "crop_intrinsics",
]


def _first(bad: np.ndarray, batch_shape) -> tuple[int, str] | None:
    """First flagged item of a flat ``[N]`` bool array: ``(flat index, "[i, j]")`` (the
    index string is ``""`` for an unbatched array), or ``None`` when nothing is flagged."""
    if not np.any(bad):
        return None
    i = int(np.argmax(bad))
    if not batch_shape:
        return i, ""
    return i, "[" + ", ".join(str(int(j)) for j in np.unravel_index(i, batch_shape)) + "]"


def _g(x) -> str:
    return format(float(x), ".6g")


def _row(v) -> str:
    return "[" + ", ".join(_g(x) for x in v) + "]"


def _check_finite(M: np.ndarray, batch, name: str, what: str) -> None:
    hit = _first(~np.all(np.isfinite(M), axis=(-2, -1)), batch)
    if hit is not None:
        i, idx = hit
        r, c = (int(j) for j in np.argwhere(~np.isfinite(M[i]))[0])
        raise ValueError(f"{name}{idx}: got a non-finite entry ({name}{idx}[{r}, {c}] = "
                         f"{M[i, r, c]}), expected {what}")


def _matrices(A, n: int, name: str, what: str):
    """``(A as an array, its batch shape, A as float64 [-1, n, n])`` after checking that it
    is a real ``[..., n, n]`` array; ``ValueError`` naming ``name`` otherwise."""
    A = np.asarray(A)
    if A.ndim < 2 or A.shape[-2:] != (n, n):
        raise ValueError(f"{name}: got shape {A.shape}, expected [..., {n}, {n}] {what}")
    if not np.issubdtype(A.dtype, np.floating) and not np.issubdtype(A.dtype, np.integer):
        raise ValueError(f"{name}: got dtype {A.dtype}, expected a real floating dtype")
    return A, A.shape[:-2], A.astype(np.float64).reshape((-1, n, n))


def _shape_str(tail) -> str:
    return "[" + ", ".join(["..."] + [str(d) for d in tail]) + "]"


def _arg(x, name: str, *tails):
    """``x`` as a float32 ``jnp`` array after checking that its shape ends in one of
    ``tails`` (tuples of ints, or of strings for free sizes such as ``"N"``) and that its
    dtype is real (bool, integer or floating). ``ValueError`` naming ``name``, the shape or
    dtype it got and the expected ``[..., a, b]`` otherwise. Static: safe under ``jit``."""
    x = jnp.asarray(x)
    shape = tuple(x.shape)
    for tail in tails:
        if len(shape) >= len(tail) and all(
                isinstance(d, str) or shape[len(shape) - len(tail) + i] == d
                for i, d in enumerate(tail)):
            break
    else:
        want = " or ".join(_shape_str(t) for t in tails)
        raise ValueError(f"{name}: got shape {shape}, expected {want}")
    if not (jnp.issubdtype(x.dtype, jnp.floating) or jnp.issubdtype(x.dtype, jnp.integer)
            or x.dtype == jnp.bool_):
        raise ValueError(f"{name}: got dtype {x.dtype}, expected a real (float) array")
    return x.astype(jnp.float32)


def check_intrinsics(K, name: str = "K") -> np.ndarray:
    """Validate (host side) pinhole intrinsics of shape ``[..., 3, 3]``.

    ``K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` must be finite, with focal lengths
    ``fx = K[..., 0, 0] > 0`` and ``fy = K[..., 1, 1] > 0`` (pixels) and last row
    ``[0, 0, 1]`` (within ``1e-6``); the skew ``s`` and the principal point are free, and a
    singular matrix is rejected.

    Raises ``ValueError`` naming ``name`` (with the batch index for a batched ``K``, e.g.
    ``K_query[2]``), the offending value and what was expected. Returns ``K`` as a float32
    NumPy array.
    """
    K, batch, M = _matrices(K, 3, name, "intrinsics")
    _check_finite(M, batch, name, "finite intrinsics")
    for label, r in (("fx", 0), ("fy", 1)):
        hit = _first(~(M[:, r, r] > 0), batch)
        if hit is not None:
            i, idx = hit
            raise ValueError(f"{name}{idx}: got {label} = K[{r}, {r}] = {_g(M[i, r, r])}, "
                             f"expected a positive focal length ({label} > 0, pixels)")
    hit = _first(np.max(np.abs(M[:, 2] - np.array([0.0, 0.0, 1.0])), axis=-1) > 1e-6, batch)
    if hit is not None:
        i, idx = hit
        raise ValueError(f"{name}{idx}: got last row {_row(M[i, 2])}, expected [0, 0, 1] "
                         "(pinhole intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]])")
    det = np.abs(np.linalg.det(M))
    hit = _first(det < 1e-12, batch)
    if hit is not None:
        i, idx = hit
        raise ValueError(f"{name}{idx}: got a singular matrix (|det| = {det[i]:.3g}), "
                         "expected invertible intrinsics")
    return K.astype(np.float32)


def check_rigid_pose(T, name: str = "T", tol: float = 1e-4) -> np.ndarray:
    """Validate (host side) rigid transforms ``[..., 4, 4]`` (e.g. ``T_ref``: object ->
    camera, metres).

    Required of every pose of the batch:

    * finite entries;
    * bottom row ``[0, 0, 0, 1]`` (within ``1e-6``);
    * an orthonormal rotation block ``R = T[:3, :3]``: ``max |R^T R - I| <= tol``
      (elementwise, computed in float64). The default ``tol = 1e-4`` accepts rotations
      stored in float32 or written with 6 significant digits (their deviation is
      ~1e-6 or less) and rejects any visible scale or shear (a scale ``1 + e`` deviates by
      ``~2e``);
    * a proper rotation, ``|det(R) - 1| <= tol``: ``det(R) = -1`` (a mirror image) is
      reported as a reflection.

    Raises ``ValueError`` naming ``name`` (with the batch index for a batch, e.g.
    ``T_ref[1]``), the measured deviation and what was expected. Returns ``T`` as a float32
    NumPy array.
    """
    T, batch, M = _matrices(T, 4, name, "rigid transforms")
    tol = float(tol)
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol: got {tol!r}, expected a positive tolerance")
    _check_finite(M, batch, name, "a finite rigid transform")
    hit = _first(np.max(np.abs(M[:, 3] - np.array([0.0, 0.0, 0.0, 1.0])), axis=-1) > 1e-6,
                 batch)
    if hit is not None:
        i, idx = hit
        raise ValueError(f"{name}{idx}: got bottom row {_row(M[i, 3])}, expected "
                         "[0, 0, 0, 1] (a rigid transform [[R, t], [0, 0, 0, 1]])")
    R = M[:, :3, :3]
    dev = np.max(np.abs(np.einsum("nji,njk->nik", R, R) - np.eye(3)), axis=(-2, -1))
    det = np.linalg.det(R)
    hit = _first(dev > tol, batch)
    if hit is not None:
        i, idx = hit
        raise ValueError(f"{name}{idx}: got a rotation block that is not orthonormal "
                         f"(max |R^T R - I| = {_g(dev[i])}, det(R) = {_g(det[i])}), expected "
                         f"a rotation matrix (max |R^T R - I| <= {tol:g}: no scale or shear)")
    hit = _first(np.abs(det - 1.0) > tol, batch)
    if hit is not None:
        i, idx = hit
        what = "a reflection" if det[i] < 0 else "an improper rotation"
        raise ValueError(f"{name}{idx}: got {what} (det(R) = {_g(det[i])}), expected a "
                         f"proper rotation with det(R) = +1 (within {tol:g})")
    return T.astype(np.float32)


def _broadcast(*named) -> tuple:
    """Broadcast the batch parts of ``(name, shape, batch_part)`` triples (``batch_part``:
    the leading dimensions of ``shape`` that broadcast, e.g. ``shape[:-2]`` of a matrix);
    ``ValueError`` naming every argument with its full shape when they do not."""
    try:
        return tuple(np.broadcast_shapes(*(tuple(b) for _, _, b in named)))
    except ValueError:
        names = ", ".join(n for n, _, _ in named)
        got = ", ".join(f"{n} {tuple(s)}" for n, s, _ in named)
        raise ValueError(f"{names}: got shapes {got}, expected leading (batch) dimensions "
                         "that broadcast against each other") from None


def backproject_points(uv: jax.Array, z: jax.Array, K: jax.Array) -> jax.Array:
    """Lift pixels to 3-D camera points.

    Args:
      uv: ``[..., N, 2]`` pixel coordinates ``(u, v)`` (column, row), float.
      z: ``[..., N]`` depth in metres along the optical axis.
      K: ``[..., 3, 3]`` intrinsics.
    Returns:
      ``[..., N, 3]`` points in the camera frame (metres): ``z * K^-1 [u, v, 1]``.
    Raises:
      ValueError naming the argument whose shape is not as above (or whose batch dimensions
      do not broadcast).
    """
    uv = _arg(uv, "uv", ("N", 2))
    z = _arg(z, "z", ("N",))
    K = _arg(K, "K", (3, 3))
    _broadcast(("uv", uv.shape, uv.shape[:-1]), ("z", z.shape, z.shape),
               ("K", K.shape, K.shape[:-2] + (1,)))
    fx = K[..., 0, 0][..., None]
    fy = K[..., 1, 1][..., None]
    cx = K[..., 0, 2][..., None]
    cy = K[..., 1, 2][..., None]
    s = K[..., 0, 1][..., None]  # skew, almost always 0
    y = (uv[..., 1] - cy) / fy
    x = (uv[..., 0] - cx - s * y) / fx
    return jnp.stack([x * z, y * z, z], axis=-1)


def backproject_depth(depth: jax.Array, K: jax.Array) -> jax.Array:
    """Back-project a whole depth map.

    Args:
      depth: ``[..., H, W]`` metres (0 = invalid; invalid pixels give ``z = 0`` points).
      K: ``[..., 3, 3]`` intrinsics (batch dimensions broadcast against ``depth``'s).
    Returns:
      ``[..., H, W, 3]`` camera-frame points.
    Raises:
      ValueError naming ``depth`` or ``K`` when its shape is not as above.
    """
    depth = _arg(depth, "depth", ("H", "W"))
    K = _arg(K, "K", (3, 3))
    batch = _broadcast(("depth", depth.shape, depth.shape[:-2]), ("K", K.shape, K.shape[:-2]))
    H, W = depth.shape[-2:]
    v, u = jnp.meshgrid(jnp.arange(H, dtype=jnp.float32), jnp.arange(W, dtype=jnp.float32),
                        indexing="ij")
    uv = jnp.broadcast_to(jnp.stack([u, v], -1).reshape(H * W, 2), batch + (H * W, 2))
    z = jnp.broadcast_to(depth, batch + (H, W)).reshape(batch + (H * W,))
    pts = backproject_points(uv, z, K)
    return pts.reshape(batch + (H, W, 3))


def project(points: jax.Array, K: jax.Array, eps: float = 1e-9):
    """Project camera-frame points to pixels.

    Args:
      points: ``[..., N, 3]`` camera-frame points (metres).
      K: ``[..., 3, 3]`` intrinsics.
    Returns:
      ``(uv, z)``: ``[..., N, 2]`` pixel coordinates and ``[..., N]`` depth. Points with
      ``z <= eps`` are projected with ``z`` clamped to ``eps`` (finite, far off-image);
      check ``z > 0`` for visibility.
    Raises:
      ValueError naming ``points`` or ``K`` when its shape is not as above.
    """
    points = _arg(points, "points", ("N", 3))
    K = _arg(K, "K", (3, 3))
    _broadcast(("points", points.shape, points.shape[:-2]), ("K", K.shape, K.shape[:-2]))
    z = points[..., 2]
    zs = jnp.where(z > eps, z, eps)
    p = jnp.einsum("...ij,...nj->...ni", K, points)
    uv = p[..., :2] / zs[..., None]
    return uv, z


def transform_points(T: jax.Array, points: jax.Array) -> jax.Array:
    """Apply ``T`` (``[..., 4, 4]``) to ``points`` (``[..., N, 3]``): ``R p + t``.

    Raises ``ValueError`` naming ``T`` or ``points`` when its shape is not as above."""
    T = _arg(T, "T", (4, 4))
    points = _arg(points, "points", ("N", 3))
    _broadcast(("T", T.shape, T.shape[:-2]), ("points", points.shape, points.shape[:-2]))
    return jnp.einsum("...ij,...nj->...ni", T[..., :3, :3], points) + T[..., None, :3, 3]


def se3(R: jax.Array, t: jax.Array) -> jax.Array:
    """Build ``[..., 4, 4]`` from ``R`` ``[..., 3, 3]`` and ``t`` ``[..., 3]``.

    Raises ``ValueError`` naming ``R`` or ``t`` when its shape is not as above."""
    R = _arg(R, "R", (3, 3))
    t = _arg(t, "t", (3,))
    batch = _broadcast(("R", R.shape, R.shape[:-2]), ("t", t.shape, t.shape[:-1]))
    top = jnp.concatenate([jnp.broadcast_to(R, batch + (3, 3)),
                           jnp.broadcast_to(t, batch + (3,))[..., None]], axis=-1)
    bottom = jnp.broadcast_to(jnp.array([0.0, 0.0, 0.0, 1.0], jnp.float32), batch + (1, 4))
    return jnp.concatenate([top, bottom], axis=-2)


def so3_exp(w: jax.Array) -> jax.Array:
    """Rotation matrix ``[..., 3, 3]`` of the rotation vector ``w`` ``[..., 3]`` (axis times
    angle in radians; Rodrigues' formula, with its Taylor series near 0 so that it and its
    derivatives are finite at ``w = 0``)."""
    w = jnp.asarray(w, jnp.float32)
    th2 = jnp.sum(w * w, -1)[..., None, None]
    small = th2 < 1e-8
    th2s = jnp.where(small, 1.0, th2)
    th = jnp.sqrt(th2s)
    a = jnp.where(small, 1.0 - th2 / 6.0, jnp.sin(th) / th)
    b = jnp.where(small, 0.5 - th2 / 24.0, (1.0 - jnp.cos(th)) / th2s)
    z = jnp.zeros_like(w[..., 0])
    K = jnp.stack([jnp.stack([z, -w[..., 2], w[..., 1]], -1),
                   jnp.stack([w[..., 2], z, -w[..., 0]], -1),
                   jnp.stack([-w[..., 1], w[..., 0], z], -1)], -2)
    return jnp.eye(3, dtype=jnp.float32) + a * K + b * (K @ K)


def _inverse(T):
    Rt = jnp.swapaxes(T[..., :3, :3], -1, -2)
    t = -jnp.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    return se3(Rt, t)


def se3_inverse(T: jax.Array) -> jax.Array:
    """Closed-form inverse of a rigid transform ``[..., 4, 4]``: ``[R^T, -R^T t]``.

    Raises ``ValueError`` naming ``T`` when it is not ``[..., 4, 4]`` (e.g. a 3x3 rotation:
    indexing it would silently clamp to a wrong 4x4)."""
    return _inverse(_arg(T, "T", (4, 4)))


def _poses(a, b, na: str, nb: str):
    a = _arg(a, na, (4, 4))
    b = _arg(b, nb, (4, 4))
    _broadcast((na, a.shape, a.shape[:-2]), (nb, b.shape, b.shape[:-2]))
    return a, b


def se3_compose(A: jax.Array, B: jax.Array) -> jax.Array:
    """``A @ B`` for batches of 4x4 transforms (apply ``B`` first, then ``A``).

    Raises ``ValueError`` naming ``A`` or ``B`` when it is not ``[..., 4, 4]``."""
    A, B = _poses(A, B, "A", "B")
    return jnp.matmul(A, B)


def rotation_error(R_est: jax.Array, R_gt: jax.Array) -> jax.Array:
    """Geodesic angle (radians, in ``[0, pi]``) between rotations ``[..., 3, 3]``.

    Uses ``atan2(||skew||, trace - 1)`` form for accuracy near 0 and pi.
    Also accepts 4x4 poses (the rotation block is used). Raises ``ValueError`` naming
    ``R_est`` or ``R_gt`` when it is neither ``[..., 3, 3]`` nor ``[..., 4, 4]``.
    """
    R_est = _arg(R_est, "R_est", (3, 3), (4, 4))[..., :3, :3]
    R_gt = _arg(R_gt, "R_gt", (3, 3), (4, 4))[..., :3, :3]
    _broadcast(("R_est", R_est.shape, R_est.shape[:-2]), ("R_gt", R_gt.shape, R_gt.shape[:-2]))
    M = jnp.einsum("...ji,...jk->...ik", R_est, R_gt)  # R_est^T R_gt
    cos2 = M[..., 0, 0] + M[..., 1, 1] + M[..., 2, 2] - 1.0
    w = jnp.stack([M[..., 2, 1] - M[..., 1, 2], M[..., 0, 2] - M[..., 2, 0],
                   M[..., 1, 0] - M[..., 0, 1]], -1)
    sin2 = jnp.sqrt(jnp.sum(w * w, -1) + 1e-30)
    return jnp.arctan2(sin2, cos2)


def translation_error(T_est: jax.Array, T_gt: jax.Array) -> jax.Array:
    """Euclidean distance (metres) between the translations of two ``[..., 4, 4]`` poses
    (or between two ``[..., 3]`` vectors; a ``[..., 4, 4]`` array is always read as poses).

    Raises ``ValueError`` naming ``T_est`` or ``T_gt`` when it is neither shape."""
    a = _arg(T_est, "T_est", (4, 4), (3,))
    b = _arg(T_gt, "T_gt", (4, 4), (3,))
    if a.shape[-2:] == (4, 4):
        a = a[..., :3, 3]
    if b.shape[-2:] == (4, 4):
        b = b[..., :3, 3]
    _broadcast(("T_est", np.shape(T_est), a.shape[:-1]), ("T_gt", np.shape(T_gt), b.shape[:-1]))
    return jnp.linalg.norm(a - b, axis=-1)


def compose_query_pose(T_q2r: jax.Array, T_ref: jax.Array) -> jax.Array:
    """Query object pose from the relative camera motion and the reference pose.

    Derivation. Let ``P_g`` be object-frame points, ``T_q`` and ``T_r`` the query and
    reference object->camera poses, so ``P_q = T_q P_g`` and ``P_r = T_r P_g``. The
    relative transform maps query-camera points to reference-camera points,
    ``P_r = T_q2r P_q``. The paper writes ``P_g = T_q^-1 P_q = T_r^-1 P_r``; substituting
    ``P_r`` gives ``T_q^-1 P_q = T_r^-1 T_q2r P_q`` for all ``P_q``, i.e.
    ``T_q^-1 = T_r^-1 T_q2r`` (the paper's equation), hence
    ``T_q = inv(T_q2r) @ T_r``.

    Args:
      T_q2r: ``[..., 4, 4]`` query-camera -> reference-camera transform.
      T_ref: ``[..., 4, 4]`` reference object->camera pose.
    Returns:
      ``[..., 4, 4]`` query object->camera pose.
    Raises:
      ValueError naming ``T_q2r`` or ``T_ref`` when it is not ``[..., 4, 4]``.
    """
    T_q2r, T_ref = _poses(T_q2r, T_ref, "T_q2r", "T_ref")
    return jnp.matmul(_inverse(T_q2r), T_ref)


def relative_pose(T_query: jax.Array, T_ref: jax.Array) -> jax.Array:
    """Ground-truth ``T_q2r = T_ref @ inv(T_query)`` (inverse of :func:`compose_query_pose`);
    both ``[..., 4, 4]`` (``ValueError`` naming the argument otherwise)."""
    T_query, T_ref = _poses(T_query, T_ref, "T_query", "T_ref")
    return jnp.matmul(T_ref, _inverse(T_query))


def crop_intrinsics(K: jax.Array, box: jax.Array, out_hw: tuple[int, int]) -> jax.Array:
    """Intrinsics of an axis-aligned crop resized to ``out_hw``.

    Args:
      K: ``[..., 3, 3]``.
      box: ``[..., 4]`` crop ``(x0, y0, x1, y1)``: continuous coordinates of the crop's
        outer edges in the source image, where source pixel ``j`` spans
        ``[j - 0.5, j + 0.5]`` (pixel centres at integers, as in
        :func:`backproject_points`); the whole image is ``(-0.5, -0.5, W - 0.5, H - 0.5)``.
      out_hw: output ``(H, W)``, positive ints (static).
    Returns:
      ``[..., 3, 3]`` such that the centre of crop pixel ``(u', v')`` is the source point
      ``u = x0 + (u' + 0.5) * (x1 - x0) / W`` (and likewise for ``v``).
    Raises:
      ValueError naming ``K``, ``box`` or ``out_hw`` when it is not as above.
    """
    K = _arg(K, "K", (3, 3))
    box = _arg(box, "box", (4,))
    batch = _broadcast(("K", K.shape, K.shape[:-2]), ("box", box.shape, box.shape[:-1]))
    try:
        H, W = (operator.index(d) for d in out_hw)
        ok = H > 0 and W > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"out_hw: got {out_hw!r}, expected (H, W) positive ints")
    sx = W / (box[..., 2] - box[..., 0])
    sy = H / (box[..., 3] - box[..., 1])
    # u' = (u - x0) * sx - 0.5
    A = jnp.zeros(batch + (3, 3), jnp.float32)
    A = A.at[..., 0, 0].set(sx).at[..., 1, 1].set(sy).at[..., 2, 2].set(1.0)
    A = A.at[..., 0, 2].set(-box[..., 0] * sx - 0.5)
    A = A.at[..., 1, 2].set(-box[..., 1] * sy - 0.5)
    return jnp.matmul(A, K)
