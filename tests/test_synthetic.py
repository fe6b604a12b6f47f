import numpy as np
import pytest
import trimesh

from singref6d_jax.data import synthetic as syn


@pytest.mark.parametrize("kind", syn.OBJECT_KINDS)
def test_backprojection_lands_on_mesh(kind):
    """Every visible object pixel, back-projected with K and inv(T_m2c), is on the mesh."""
    pair = syn.make_pair(kind, axis="x", angle_deg=25, hw=(120, 160), distance=0.35, seed=3)
    for view in (pair.query, pair.ref):
        v, u = np.nonzero(view.mask)
        assert len(v) > 300
        z = view.depth[v, u].astype(np.float64)
        K = view.K.astype(np.float64)
        x = (u - K[0, 2]) / K[0, 0] * z
        y = (v - K[1, 2]) / K[1, 1] * z
        p_cam = np.stack([x, y, z], -1)
        T = view.T_m2c.astype(np.float64)
        p_obj = (p_cam - T[:3, 3]) @ T[:3, :3]
        _, dist, _ = trimesh.proximity.closest_point(pair.mesh, p_obj)
        assert dist.max() < 1e-4, dist.max()
        # background pixels lie on the background plane, behind the object
        assert np.all(view.depth[~view.mask] >= view.depth[view.mask].max())


def test_render_outputs_and_determinism():
    a = syn.make_pair("cylinder", hw=(64, 96), seed=5)
    b = syn.make_pair("cylinder", hw=(64, 96), seed=5)
    c = syn.make_pair("cylinder", hw=(64, 96), seed=6)
    for view in (a.query, a.ref):
        assert view.rgb.dtype == np.uint8 and view.rgb.shape == (64, 96, 3)
        assert view.depth.dtype == np.float32 and view.depth.shape == (64, 96)
        assert view.mask.dtype == bool and view.K.shape == (3, 3) and view.T_m2c.shape == (4, 4)
    np.testing.assert_array_equal(a.query.rgb, b.query.rgb)
    assert not np.array_equal(a.query.rgb, c.query.rgb)
    # ground-truth relative pose
    np.testing.assert_allclose(a.T_q2r @ a.query.T_m2c, a.ref.T_m2c, atol=1e-5)


def test_controls_gain_background_distance_angle():
    mesh = syn.make_object("box")
    K = syn.default_intrinsics((96, 128))
    T = syn.look_at_pose(0.4)
    bright = syn.render(mesh, T, K, (96, 128), gain=1.0, noise_std=0)
    dark = syn.render(mesh, T, K, (96, 128), gain=0.3, noise_std=0)
    assert dark.rgb.mean() < 0.45 * bright.rgb.mean()
    np.testing.assert_array_equal(dark.mask, bright.mask)
    other_bg = syn.render(mesh, T, K, (96, 128), background="plain")
    assert not np.array_equal(other_bg.rgb[~other_bg.mask], bright.rgb[~bright.mask])
    far = syn.render(mesh, syn.look_at_pose(0.8), K, (96, 128))
    assert far.mask.sum() < 0.5 * bright.mask.sum()
    # relative rotation of the pair equals the requested angle about the requested axis
    for axis in ("x", "z"):
        p = syn.make_pair("box", axis=axis, angle_deg=40, hw=(64, 64))
        R = p.T_q2r[:3, :3].astype(np.float64)
        ang = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
        assert abs(np.rad2deg(ang) - 40) < 1e-3
        e = np.eye(3)["xyz".index(axis)]
        np.testing.assert_allclose(np.abs(R @ e), e, atol=1e-5)  # the axis is fixed


def test_bad_input():
    with pytest.raises(ValueError, match="kind"):
        syn.make_object("sphere")
    with pytest.raises(ValueError, match="hw"):
        syn.render(syn.make_object("box"), syn.look_at_pose(0.4), syn.default_intrinsics((64, 64)), (0, 64))
    with pytest.raises(ValueError, match="gain"):
        syn.render(syn.make_object("box"), syn.look_at_pose(0.4), syn.default_intrinsics((64, 64)), (64, 64), gain=0)
    with pytest.raises(ValueError, match="axis"):
        syn.make_pair(axis="w")
    with pytest.raises(ValueError, match="K"):
        syn.render(syn.make_object("box"), syn.look_at_pose(0.4), np.zeros((3, 3)), (64, 64))
