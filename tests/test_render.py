"""Tests of the VSD depth rasteriser against analytic depth of planes and box faces."""

import numpy as np
import pytest
import trimesh

from singref6d_jax.metrics.render import depth_to_distance, render_depth

H, W = 60, 80
K = np.array([[70.0, 0.0, 39.3], [0.0, 72.0, 29.6], [0.0, 0.0, 1.0]])


def _rot(axis, ang):
    return trimesh.transformations.rotation_matrix(ang, axis)[:3, :3]


def _pix_rays():
    v, u = np.meshgrid(np.arange(H, dtype=float), np.arange(W, dtype=float), indexing="ij")
    return np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T   # z = 1 rays


def test_tilted_square_matches_ray_plane_intersection():
    # A 0.3 x 0.3 m square in the object XY plane (two triangles), tilted and in front.
    s = 0.15
    V = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]], float)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    T = np.eye(4)
    T[:3, :3] = _rot([1, 0.3, 0], 0.6) @ _rot([0, 0, 1], 0.2)
    T[:3, 3] = [0.013, -0.021, 0.9]
    d = render_depth((V, F), T, K, (H, W))
    assert d.dtype == np.float32 and d.shape == (H, W)

    # Analytic: plane through T[:3,3] with normal R[:, 2]; intersect every pixel ray.
    n = T[:3, :3][:, 2]
    rays = _pix_rays()
    lam = (n @ T[:3, 3]) / (rays @ n)
    P = rays * lam[..., None]
    local = (P - T[:3, 3]) @ T[:3, :3]           # back to object coordinates
    lx, ly = np.abs(local[..., 0]), np.abs(local[..., 1])
    inside = (lx < s) & (ly < s) & (lam > 0)
    # the fixture has no pixel centre within 1e-6 m of the border (ambiguous coverage)
    loose = (lx < s + 1e-6) & (ly < s + 1e-6)
    strict = (lx < s - 1e-6) & (ly < s - 1e-6)
    assert not (loose & ~strict).any()
    assert inside.sum() > 400
    np.testing.assert_array_equal(d > 0, inside)
    np.testing.assert_allclose(d[inside], P[inside][:, 2], rtol=0, atol=2e-6)


def test_box_front_face_depth_and_silhouette():
    a, b, c = 0.12, 0.08, 0.06
    box = trimesh.creation.box(extents=(a, b, c))
    z0 = 0.5
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, z0]
    d = render_depth(box, T, K, (H, W))
    zf = z0 - c / 2
    v, u = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    x = (u - K[0, 2]) / K[0, 0] * zf
    y = (v - K[1, 2]) / K[1, 1] * zf
    rect = (np.abs(x) < a / 2) & (np.abs(y) < b / 2)
    np.testing.assert_array_equal(d > 0, rect)
    np.testing.assert_allclose(d[rect], zf, atol=1e-6)


def test_nearer_surface_wins_and_behind_camera_is_empty():
    s = 0.2
    V = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]], float)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    far = V * 5 + [0, 0, 1.0]          # 2 m wide: fills the image
    near = V * 0.25 + [0.0, 0.0, 0.6]
    mesh = (np.concatenate([far, near]), np.concatenate([F, F + 4]))
    d = render_depth(mesh, np.eye(4), K, (H, W))
    centre = d[int(K[1, 2]), int(K[0, 2])]
    assert abs(centre - 0.6) < 1e-6
    assert np.isclose(d[2, 2], 1.0, atol=1e-6)       # corner sees only the far plane
    T = np.eye(4)
    T[2, 3] = -2.0                                  # whole mesh behind the camera
    assert not render_depth(mesh, T, K, (H, W)).any()


def _per_face_reference(vertices_cam: np.ndarray, faces: np.ndarray, K: np.ndarray,
              hw: tuple[int, int], znear: float = 1e-3):
    """Exact z-buffer of a triangle mesh given in camera coordinates.

    Args:
      vertices_cam: ``[V, 3]`` camera-frame vertices (metres).
      faces: ``[F, 3]`` int vertex indices.
      K: ``[3, 3]`` intrinsics. hw: ``(H, W)``.
    Returns:
      ``(depth, face_id)``: float64 ``[H, W]`` depth of the nearest surface at each pixel
      centre (``inf`` where none) and int64 ``[H, W]`` face index (``-1`` where none).
      Depth is perspective-correct (``1/z`` interpolated linearly in screen space), i.e. the
      exact intersection of the pixel ray with the triangle's plane. Triangles with a vertex
      closer than ``znear`` are skipped (no clipping).
    """
    H, W = (int(hw[0]), int(hw[1]))
    V = np.asarray(vertices_cam, np.float64)
    Fc = np.asarray(faces, np.int64)
    K = np.asarray(K, np.float64)
    depth = np.full((H, W), np.inf)
    fid = np.full((H, W), -1, np.int64)
    z = V[:, 2]
    zs = np.where(z > znear, z, 1.0)
    uv = (V @ K.T)[:, :2] / zs[:, None]
    tri = uv[Fc]                       # [F, 3, 2]
    tz = z[Fc]                         # [F, 3]
    ok = np.all(tz > znear, axis=1)
    lo = np.floor(tri.min(axis=1)).astype(np.int64) + 0
    hi = np.ceil(tri.max(axis=1)).astype(np.int64)
    ok &= (hi[:, 0] >= 0) & (lo[:, 0] <= W - 1) & (hi[:, 1] >= 0) & (lo[:, 1] <= H - 1)
    for f in np.nonzero(ok)[0]:
        x0, y0 = max(lo[f, 0], 0), max(lo[f, 1], 0)
        x1, y1 = min(hi[f, 0], W - 1), min(hi[f, 1], H - 1)
        if x1 < x0 or y1 < y0:
            continue
        (ax, ay), (bx, by), (cx, cy) = tri[f]
        den = (by - cy) * (ax - cx) + (cx - bx) * (ay - cy)
        if abs(den) < 1e-12:
            continue
        xs = np.arange(x0, x1 + 1, dtype=np.float64)
        ys = np.arange(y0, y1 + 1, dtype=np.float64)[:, None]
        w0 = ((by - cy) * (xs - cx) + (cx - bx) * (ys - cy)) / den
        w1 = ((cy - ay) * (xs - cx) + (ax - cx) * (ys - cy)) / den
        w2 = 1.0 - w0 - w1
        eps = -1e-9
        inside = (w0 >= eps) & (w1 >= eps) & (w2 >= eps)
        if not inside.any():
            continue
        invz = w0 / tz[f, 0] + w1 / tz[f, 1] + w2 / tz[f, 2]
        zz = np.where(inside & (invz > 0), 1.0 / np.where(invz > 0, invz, 1.0), np.inf)
        sub = depth[y0:y1 + 1, x0:x1 + 1]
        closer = zz < sub
        sub[closer] = zz[closer]
        fid[y0:y1 + 1, x0:x1 + 1][closer] = f
    return depth, fid


def test_agrees_with_independent_per_face_rasteriser():
    from singref6d_jax.data import synthetic as synth
    from singref6d_jax.metrics.render import rasterize

    mesh = synth.make_object("mug")
    Ks = synth.default_intrinsics((48, 64))
    T = synth.look_at_pose(0.35, 20.0, 35.0).astype(np.float64)
    ours = render_depth(mesh, T, Ks, (48, 64))
    Vc = np.asarray(mesh.vertices) @ T[:3, :3].T + T[:3, 3]
    theirs, their_fid = _per_face_reference(Vc, mesh.faces, Ks, (48, 64))
    theirs = np.where(np.isfinite(theirs), theirs, 0.0)
    np.testing.assert_array_equal(ours > 0, theirs > 0)
    np.testing.assert_allclose(ours, theirs, atol=1e-6)
    _, fid = rasterize(mesh, T, Ks, (48, 64))
    same = fid == their_fid
    # faces may differ only where two faces meet at exactly the same depth (shared edges)
    assert same.mean() > 0.97
    z_mine = np.where(fid >= 0, ours, 0)
    assert np.allclose(z_mine[~same], theirs[~same], atol=1e-6)


def test_depth_to_distance():
    depth = np.full((H, W), 2.0)
    depth[0, 0] = 0.0
    dist = depth_to_distance(depth, K)
    i, j = 10, 70
    ray = np.array([(j - K[0, 2]) / K[0, 0], (i - K[1, 2]) / K[1, 1], 1.0])
    assert np.isclose(dist[i, j], 2.0 * np.linalg.norm(ray))
    assert dist[0, 0] == 0.0
    assert np.all(dist[depth > 0] >= 2.0)


@pytest.mark.parametrize("kwargs,match", [
    ({"T_m2c": np.eye(3)}, "T_m2c"),
    ({"K": np.zeros((3, 3))}, "K"),
    ({"hw": (0, 5)}, "hw"),
    ({"mesh": "box"}, "mesh"),
    ({"mesh": (np.zeros((3, 3)), np.array([[0, 1, 5]]))}, "faces"),
])
def test_bad_input_raises(kwargs, match):
    args = {"mesh": trimesh.creation.box(), "T_m2c": np.eye(4), "K": K, "hw": (H, W)}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        render_depth(args["mesh"], args["T_m2c"], args["K"], args["hw"])
