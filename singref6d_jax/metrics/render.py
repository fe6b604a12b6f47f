"""Depth rendering of a triangle mesh at a pose (host-side NumPy z-buffer).

Used by the VSD pose metric (:func:`singref6d_jax.metrics.pose.vsd`), which needs the
depth of the object model seen at the estimated and at the ground-truth pose.

Conventions (as in :mod:`singref6d_jax.geometry`):

* the mesh is given in the object/model frame, in metres;
* ``T_m2c`` is the 4x4 object -> camera pose, ``p_cam = R p_obj + t``;
* pixel centres sit at integer ``(u, v) = (column, row)``: pixel ``[i, j]`` is sampled at
  ``(u, v) = (j, i)``;
* the output depth is float32 metres along the optical axis (``z``), ``0`` where the
  model does not cover the pixel centre.

The depth of a covered pixel is exact up to float64 rounding: it is the intersection of the
pixel-centre ray ``z * K^-1 [u, v, 1]`` with the plane of the nearest covering triangle
(``z = (n . p0) / (n . K^-1 [u, v, 1])``), not an interpolation.

Coverage: a pixel centre is covered by a triangle when its three 2-D barycentric
coordinates are all ``>= -1e-9`` (centres exactly on a shared edge are covered by both
triangles; the z-buffer keeps the nearer one, so closed meshes have no cracks).

Near plane: triangles with any vertex at ``z <= znear`` (default 1 mm) are dropped whole
(no clipping). VSD evaluates objects in front of the camera, where this never triggers;
a model pushed behind the camera simply renders empty.

The rasteriser is vectorised over (triangle, pixel-in-bounding-box) candidates, processed
in chunks of at most ``chunk`` candidates to bound memory.
"""

from __future__ import annotations

import numpy as np

__all__ = ["rasterize", "render_depth", "depth_to_distance", "mesh_arrays"]


def mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """``(vertices float64 [V, 3], faces int64 [F, 3])`` of a ``trimesh.Trimesh`` or of a
    ``(vertices, faces)`` pair. Raises ``ValueError`` for anything else."""
    if isinstance(mesh, (tuple, list)) and len(mesh) == 2:
        V, F = mesh
    elif hasattr(mesh, "vertices") and hasattr(mesh, "faces"):
        V, F = mesh.vertices, mesh.faces
    else:
        raise ValueError(f"mesh: got {type(mesh).__name__}, expected a trimesh.Trimesh or a "
                         "(vertices [V,3], faces [F,3]) pair")
    V = np.asarray(V, np.float64)
    F = np.asarray(F)
    if V.ndim != 2 or V.shape[1] != 3 or V.shape[0] == 0:
        raise ValueError(f"mesh vertices: got shape {V.shape}, expected [V, 3] with V > 0")
    if not np.all(np.isfinite(V)):
        raise ValueError("mesh vertices: got non-finite values, expected finite metres")
    if F.ndim != 2 or F.shape[1] != 3 or not np.issubdtype(F.dtype, np.integer):
        raise ValueError(f"mesh faces: got shape {F.shape} dtype {F.dtype}, "
                         "expected integer [F, 3]")
    F = F.astype(np.int64)
    if F.size and (F.min() < 0 or F.max() >= V.shape[0]):
        raise ValueError(f"mesh faces: got indices in [{F.min()}, {F.max()}], "
                         f"expected indices in [0, {V.shape[0] - 1}]")
    return V, F


def _check_pose(T, name="T_m2c") -> np.ndarray:
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name}: got shape {T.shape}, expected [4, 4]")
    if not np.all(np.isfinite(T)):
        raise ValueError(f"{name}: got non-finite entries, expected a finite rigid transform")
    return T


def _check_K(K, name="K") -> np.ndarray:
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"{name}: got shape {K.shape}, expected [3, 3]")
    if not np.all(np.isfinite(K)) or abs(K[0, 0] * K[1, 1]) < 1e-12:
        raise ValueError(f"{name}: got {K.tolist()}, expected finite intrinsics with fx, fy != 0")
    return K


def _check_hw(hw) -> tuple[int, int]:
    try:
        H, W = int(hw[0]), int(hw[1])
        ok = len(hw) == 2 and H == hw[0] and W == hw[1] and H > 0 and W > 0
    except Exception:
        ok = False
    if not ok:
        raise ValueError(f"hw: got {hw!r}, expected (H, W) with two positive ints")
    return H, W


def render_depth(mesh, T_m2c, K, hw, *, znear: float = 1e-3,
                 chunk: int = 1 << 21) -> np.ndarray:
    """Z-buffer depth of ``mesh`` seen at pose ``T_m2c`` through intrinsics ``K``.

    Args:
      mesh: ``trimesh.Trimesh`` or ``(vertices [V, 3], faces [F, 3])``, object frame, metres.
      T_m2c: ``[4, 4]`` object -> camera pose (metres).
      K: ``[3, 3]`` intrinsics (pixels).
      hw: output size ``(H, W)``.
      znear: triangles with a vertex at ``z <= znear`` metres are skipped.
      chunk: max (triangle, pixel) candidates processed at once (memory bound).
    Returns:
      float32 ``[H, W]`` depth in metres along the camera ``z`` axis, ``0`` = not covered.
    """
    depth, _ = rasterize(mesh, T_m2c, K, hw, znear=znear, chunk=chunk)
    return np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)


def rasterize(mesh, T_m2c, K, hw, *, znear: float = 1e-3, chunk: int = 1 << 21):
    """Z-buffer of ``mesh`` at ``T_m2c``: the nearest surface and its face at every pixel.

    Same arguments as :func:`render_depth`. Returns ``(depth, face_id)``: float64
    ``[H, W]`` metres (``inf`` = not covered) and int64 ``[H, W]`` index of the visible
    face in ``mesh.faces`` (``-1`` = not covered).
    """
    V, F = mesh_arrays(mesh)
    T = _check_pose(T_m2c)
    Kd = _check_K(K)
    H, W = _check_hw(hw)
    if not (np.isfinite(znear) and znear > 0):
        raise ValueError(f"znear: got {znear!r}, expected a positive distance in metres")
    zbuf = np.full(H * W, np.inf)
    fid = np.full(H * W, -1, np.int64)
    empty = (zbuf.reshape(H, W), fid.reshape(H, W))
    if F.shape[0] == 0:
        return empty

    Vc = V @ T[:3, :3].T + T[:3, 3]                       # camera frame
    tri = Vc[F]                                           # [F, 3, 3]
    front = np.all(tri[:, :, 2] > znear, axis=1)
    face_index = np.nonzero(front)[0]
    tri = tri[front]
    if tri.shape[0] == 0:
        return empty
    uvw = tri @ Kd.T
    uv = uvw[..., :2] / uvw[..., 2:3]                     # [F, 3, 2] pixel coordinates

    # Triangle plane n . p = c in the camera frame.
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    c = np.einsum("fi,fi->f", n, tri[:, 0])
    # Screen-space signed double area (drop edge-on / degenerate triangles).
    e1 = uv[:, 1] - uv[:, 0]
    e2 = uv[:, 2] - uv[:, 0]
    area = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]

    lo = np.ceil(uv.min(axis=1) - 1e-9).astype(np.int64)
    hi = np.floor(uv.max(axis=1) + 1e-9).astype(np.int64)
    lo[:, 0] = np.maximum(lo[:, 0], 0)
    lo[:, 1] = np.maximum(lo[:, 1], 0)
    hi[:, 0] = np.minimum(hi[:, 0], W - 1)
    hi[:, 1] = np.minimum(hi[:, 1], H - 1)
    bw = hi[:, 0] - lo[:, 0] + 1
    bh = hi[:, 1] - lo[:, 1] + 1
    keep = (bw > 0) & (bh > 0) & (np.abs(area) > 1e-12)
    idx = np.nonzero(keep)[0]
    if idx.size == 0:
        return empty
    counts = (bw * bh)[idx]

    Kinv = np.linalg.inv(Kd)
    # Split the kept triangles into chunks of <= `chunk` candidates (>= 1 triangle each).
    csum = np.cumsum(counts)
    starts = [0]
    while starts[-1] < idx.size:
        base = csum[starts[-1] - 1] if starts[-1] > 0 else 0
        end = int(np.searchsorted(csum, base + chunk, side="right"))
        starts.append(max(end, starts[-1] + 1))
    for a, b in zip(starts[:-1], starts[1:]):
        fi = idx[a:b]
        cnt = counts[a:b]
        tot = int(cnt.sum())
        owner = np.repeat(np.arange(fi.size), cnt)
        first = np.repeat(np.cumsum(cnt) - cnt, cnt)
        local = np.arange(tot) - first
        f = fi[owner]
        px = lo[f, 0] + local % bw[f]
        py = lo[f, 1] + local // bw[f]
        pu = px.astype(np.float64)
        pv = py.astype(np.float64)
        # Barycentric coordinates in screen space.
        p0 = uv[f, 0]
        du = pu - p0[:, 0]
        dv = pv - p0[:, 1]
        ar = area[f]
        b1 = (du * e2[f, 1] - dv * e2[f, 0]) / ar
        b2 = (e1[f, 0] * dv - e1[f, 1] * du) / ar
        b0 = 1.0 - b1 - b2
        inside = (b0 >= -1e-9) & (b1 >= -1e-9) & (b2 >= -1e-9)
        if not inside.any():
            continue
        f = f[inside]
        pu, pv = pu[inside], pv[inside]
        px, py = px[inside], py[inside]
        # Ray-plane intersection: ray direction d = K^-1 [u, v, 1] (d_z = 1).
        dx = Kinv[0, 0] * pu + Kinv[0, 1] * pv + Kinv[0, 2]
        dy = Kinv[1, 0] * pu + Kinv[1, 1] * pv + Kinv[1, 2]
        dz = Kinv[2, 0] * pu + Kinv[2, 1] * pv + Kinv[2, 2]
        den = n[f, 0] * dx + n[f, 1] * dy + n[f, 2] * dz
        ok = np.abs(den) > 1e-300
        z = np.where(ok, c[f] / np.where(ok, den, 1.0), np.inf) * dz
        z = np.where(z > 0, z, np.inf)
        # nearest candidate per pixel within the chunk, then against the z-buffer
        pix = py * W + px
        order = np.lexsort((z, pix))
        pix, z, f = pix[order], z[order], f[order]
        first = np.r_[True, pix[1:] != pix[:-1]]
        pix, z, f = pix[first], z[first], f[first]
        better = z < zbuf[pix]
        zbuf[pix[better]] = z[better]
        fid[pix[better]] = face_index[f[better]]
    return zbuf.reshape(H, W), fid.reshape(H, W)




def depth_to_distance(depth, K) -> np.ndarray:
    """Depth (``z``) image -> distance-from-camera-centre image (float64, same units).

    ``dist[i, j] = depth[i, j] * ||K^-1 [j, i, 1]||``; pixels with ``depth == 0`` stay 0.
    This is the conversion the BOP toolkit applies before the VSD visibility test.
    """
    depth = np.asarray(depth, np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth: got shape {depth.shape}, expected [H, W]")
    Kd = _check_K(K)
    H, W = depth.shape
    v, u = np.meshgrid(np.arange(H, dtype=np.float64), np.arange(W, dtype=np.float64),
                       indexing="ij")
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(Kd).T
    rays = rays / rays[..., 2:3]
    return depth * np.linalg.norm(rays, axis=-1)
