"""PointDSC (issue #30): parity of models/pointdsc.py, through our converter, with the
official model restated in torch (testing/references.py), on seeded random weights with
perturbed BatchNorm statistics: the test path on N = 200 / 500 with 50 % / 80 % outliers,
batch 2 (ours) against batch 1 run twice (official); the training forward (logits, M, the
running statistics), the losses and their gradients; padded slots; too few
correspondences; the converter's strict keys; one trace per shape."""

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from singref6d_jax import status as st  # noqa: E402
from singref6d_jax.checkpoint import (CheckpointFileError, CheckpointMismatchError,  # noqa: E402
                                      flatten_tree, unflatten_tree)
from singref6d_jax.convert.pointdsc import convert_checkpoint, convert_state_dict  # noqa: E402
from singref6d_jax.models import pointdsc as P  # noqa: E402
from testing import references as R  # noqa: E402

# the release architecture (12 x 128), a smaller k to keep torch's loops short
RELEASE = dict(num_layers=12, num_channels=128, k=40)
SMALL = dict(num_layers=3, num_channels=32, k=10)


def _official(arch, seed=0, positive=True):
    return R.calibrated_official_pointdsc(seed, positive=positive, **arch).double()


def _ours(m, **over):
    sd = {k: v.float().numpy() for k, v in m.state_dict().items()}
    flat, cfg = convert_state_dict(sd, {"k": m.k, "inlier_threshold": m.inlier_threshold})
    cfg = P.PointDSCConfig(**{**cfg.to_dict(), "input_scale": 1.0, **over})
    return unflatten_tree(flat), cfg


_pair = R.pointdsc_problem


def _official_test(m, src, dst):
    s, d = torch.tensor(src)[None], torch.tensor(dst)[None]
    with torch.no_grad():
        return m({"corr_pos": R.pointdsc_corr_pos(s, d), "src_keypts": s, "tgt_keypts": d,
                  "testing": True})


_apply = jax.jit(P.apply, static_argnums=1)


@pytest.fixture(scope="module")
def release():
    m = _official(RELEASE)
    return m, *_ours(m)


@pytest.mark.parametrize("n, outliers", [(200, 0.5), (200, 0.8), (500, 0.5), (500, 0.8)])
def test_test_path_matches_the_official(release, n, outliers):
    m, var, cfg = release
    pairs = [_pair(10 * n + i + int(outliers * 10), n, outliers) for i in range(2)]
    src = np.stack([p[0] for p in pairs]).astype(np.float32)
    dst = np.stack([p[1] for p in pairs]).astype(np.float32)
    out = jax.device_get(_apply(var, cfg, src, dst, None))
    n_seeds = int(n * m.ratio)
    for b, (s, d, _) in enumerate(pairs):
        ref = _official_test(m, s, d)
        np.testing.assert_array_equal(out["seeds"][b, :n_seeds], ref["seeds"][0].numpy())
        assert out["seed_active"][b].sum() == n_seeds
        np.testing.assert_array_equal(out["labels"][b], ref["final_labels"][0].numpy() > 0)
        lg = ref["logits"][0].numpy()
        assert np.abs(out["logits"][b] - lg).max() <= 1e-5 * np.abs(lg).max()
        np.testing.assert_allclose(out["fitness"][b, :n_seeds],
                                   ref["seed_fitness"][0].numpy(), atol=1e-6)
        np.testing.assert_allclose(out["T_raw"][b], ref["final_trans"][0].numpy(), atol=1e-5)
        # the pose is right: the inliers carry it
        assert out["valid"][b] and out["status"][b] == st.OK
    # the problem is solvable: the official pose recovers the planted motion
    assert (out["labels"].sum(1) > 0.5 * (1 - outliers) * n).all()


def test_training_forward_losses_and_gradients_match_the_official():
    m = _official(SMALL, seed=3, positive=False).train()
    var, cfg = _ours(m)
    pairs = [_pair(70 + i, 120, 0.6) for i in range(2)]
    s = torch.tensor(np.stack([p[0] for p in pairs]))
    d = torch.tensor(np.stack([p[1] for p in pairs]))
    T_gt = torch.tensor(np.stack([p[2] for p in pairs]))
    res = torch.linalg.norm(R.pointdsc_transform(s, T_gt) - d, dim=-1)
    gt = (res < 0.1).double()
    ref = m({"corr_pos": R.pointdsc_corr_pos(s, d), "src_keypts": s, "tgt_keypts": d})
    loss = R.pointdsc_classification_loss(ref["logits"], gt, balanced=False) + \
        R.pointdsc_spectral_matching_loss(ref["M"], gt, balanced=True)
    loss.backward()

    src, dst = s.numpy().astype(np.float32), d.numpy().astype(np.float32)
    labels = jnp.asarray(gt.numpy(), jnp.float32)

    def ours(params):
        out, stats = P.forward_train({"params": params, "batch_stats": var["batch_stats"]},
                                     cfg, src, dst, None)
        lg = out["logits"]
        bce = jnp.mean(jnp.maximum(lg, 0) - lg * labels + jnp.log1p(jnp.exp(-jnp.abs(lg))))
        gM = labels[:, :, None] * labels[:, None, :] * (1 - jnp.eye(lg.shape[1]))
        p = jnp.sum((out["M"] - 1) ** 2 * gM, (1, 2)) / (jnp.maximum(gM.sum((1, 2)) - 1, 0) + 1)
        q = jnp.sum(out["M"] ** 2 * (1 - gM), (1, 2)) / (
            jnp.maximum((1 - gM).sum((1, 2)) - 1, 0) + 1)
        return bce + jnp.mean(0.5 * p + 0.5 * q), (out, stats)

    (val, (out, stats)), grads = jax.jit(jax.value_and_grad(ours, has_aux=True))(var["params"])
    lg = ref["logits"].detach().numpy()
    assert np.abs(np.asarray(out["logits"]) - lg).max() <= 1e-5 * np.abs(lg).max()
    np.testing.assert_allclose(np.asarray(out["M"]), ref["M"].detach().numpy(), atol=1e-5)
    np.testing.assert_allclose(float(val), float(loss), rtol=1e-5)
    # gradients and the updated running statistics, through the converter's name map
    g_sd = {k: p.grad for k, p in m.named_parameters() if p.grad is not None}
    g_sd.update({k: v for k, v in m.state_dict().items() if "running" in k})
    g_flat, _ = convert_state_dict({k: v.detach().float().numpy() for k, v in
                                    {**m.state_dict(), **g_sd}.items()},
                                   {"k": m.k})
    ours_flat = flatten_tree({"params": grads, "batch_stats": stats})
    assert set(ours_flat) == set(g_flat)
    top = max(np.abs(v).max() for k, v in g_flat.items() if k.startswith("params/"))
    for name, want in g_flat.items():
        got = np.asarray(ours_flat[name])
        if np.abs(want).max() <= 1e-6 * top:
            # a bias before a training-mode BatchNorm (or one that only shifts a softmax's
            # input to one): zero gradient in exact arithmetic, rounding only
            assert np.abs(got).max() <= 1e-6 * top, name
        else:
            assert np.abs(got - want).max() <= 1e-5 * np.abs(want).max(), name


def test_padded_and_shuffled_slots_change_nothing():
    m = _official(SMALL, seed=5)
    var, cfg = _ours(m, nms_radius=0.05)
    src, dst, _ = _pair(99, 150, 0.5)
    r = np.random.default_rng(1)
    big_s = r.normal(size=(300, 3)) * 50          # garbage in the padded slots
    big_d = r.normal(size=(300, 3)) * 50
    perm = r.permutation(300)
    valid = np.zeros(300, bool)
    big_s[:150], big_d[:150], valid[:150] = src, dst, True
    big_s, big_d, valid = big_s[perm], big_d[perm], valid[perm]
    big_s[~valid][:3] = np.nan                     # and non-finite ones
    a = jax.device_get(_apply(var, cfg, src[None].astype(np.float32),
                              dst[None].astype(np.float32), None))
    b = jax.device_get(_apply(var, cfg, big_s[None].astype(np.float32),
                              big_d[None].astype(np.float32), valid[None]))
    inv = np.argsort(perm)[:150]                   # slot of original i in the padded set
    assert b["seed_active"].sum() == a["seed_active"].sum() == 15
    np.testing.assert_array_equal(inv[a["seeds"][0, :15]], b["seeds"][0, :15])
    np.testing.assert_array_equal(a["labels"][0], b["labels"][0][inv])
    assert not b["labels"][0][~valid].any() and not b["inliers"][0][~valid].any()
    np.testing.assert_allclose(a["logits"][0], b["logits"][0][inv], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(a["T"][0], b["T"][0], atol=1e-5)
    assert a["valid"][0] and b["valid"][0]


@pytest.mark.parametrize("n_valid", [0, 1, 5, 10])
def test_too_few_correspondences_are_invalid_never_nan(n_valid):
    m = _official(SMALL, seed=6)
    var, cfg = _ours(m)                            # k = 10: needs 11 valid slots
    src, dst, _ = _pair(5, 64, 0.0)
    valid = np.arange(64) < n_valid
    out = jax.device_get(_apply(var, cfg, src[None].astype(np.float32),
                                dst[None].astype(np.float32), valid[None]))
    assert not out["valid"][0] and out["status"][0] == st.TOO_FEW_MATCHES
    assert np.isfinite(out["T"]).all() and np.array_equal(out["T"][0], np.eye(4))
    assert out["confidence"][0] == 0 and not out["inliers"].any()


def test_converter_strict_keys_round_trip_and_errors(tmp_path):
    m = _official(SMALL, seed=2)
    f = tmp_path / "model_best.pkl"
    torch.save(m.float().state_dict(), f)
    (tmp_path / "config.json").write_text('{"k": 10, "num_layers": 3, "sigma_d": 0.1, '
                                          '"inlier_threshold": 0.1, "num_iterations": 7}')
    npz, side, cfg = convert_checkpoint(f, tmp_path / "pdsc.npz")
    assert cfg.num_layers == 3 and cfg.num_channels == 32 and cfg.k == 10
    assert cfg.num_iterations == 7 and cfg.input_scale == pytest.approx(10.0)
    var, cfg2 = P.load(npz)
    assert cfg2 == cfg
    sd = m.state_dict()
    np.testing.assert_array_equal(np.asarray(var["params"]["encoder"]["layer0"]["kernel"]),
                                  sd["encoder.layer0.weight"][:, :, 0].numpy().T)
    np.testing.assert_array_equal(
        np.asarray(var["batch_stats"]["encoder"]["nonlocal_2"]["message_bn_1"]["var"]),
        sd["encoder.blocks.NonLocal_layer_2.fc_message.4.running_var"].numpy())
    base = {k: v.numpy() for k, v in sd.items()}
    with pytest.raises(CheckpointMismatchError, match="projection_k"):
        convert_state_dict({k: v for k, v in base.items() if "NonLocal_layer_1.projection_k"
                            not in k})
    with pytest.raises(CheckpointMismatchError, match="extra.weight"):
        convert_state_dict({**base, "extra.weight": np.zeros(3)})
    with pytest.raises(CheckpointMismatchError, match="sigma_spat"):
        convert_state_dict(base, {"sigma_d": 1.2})
    with pytest.raises(CheckpointMismatchError, match="num_layers"):
        convert_state_dict(base, {"num_layers": 12})
    bad = tmp_path / "garbage.pkl"
    bad.write_bytes(b"\x80\x04garbage" * 10)
    with pytest.raises(CheckpointFileError, match="garbage.pkl"):
        convert_checkpoint(bad, tmp_path / "x.npz")
    with pytest.raises(ValueError, match="input_scale"):
        P.PointDSCConfig(input_scale=0.0)


def test_apply_traces_once_per_shape():
    m = _official(SMALL, seed=7)
    var, cfg = _ours(m)
    traces = []

    def counted(v, s, d, ok):
        traces.append(s.shape)
        return P.apply(v, cfg, s, d, ok)

    f = jax.jit(counted)
    src, dst, _ = _pair(8, 64, 0.5)
    for i in range(3):
        f(var, src[None] + i, dst[None] + i, np.ones((1, 64), bool))
    f(var, np.stack([src, src]), np.stack([dst, dst]), np.ones((2, 64), bool))
    assert traces == [(1, 64, 3), (2, 64, 3)]


def test_fewer_than_k_plus_one_runs_as_the_official_small_k_when_allowed():
    # min_correspondences below k + 1: a pair with n <= k correspondences gets the official's
    # k = n - 1 (every other correspondence is a seed's neighbour), padded slots ignored
    m = _official(SMALL, seed=4)                   # k = 10; the official takes min(k, n - 1)
    var, cfg = _ours(m, min_correspondences=5, nms_radius=0.05)
    src, dst, _ = _pair(31, 9, 0.2)
    pad_s, pad_d, ok = np.zeros((40, 3)), np.zeros((40, 3)), np.zeros(40, bool)
    pad_s[:9], pad_d[:9], ok[:9] = src, dst, True
    args = (pad_s[None].astype(np.float32), pad_d[None].astype(np.float32), ok[None])
    out = jax.device_get(_apply(var, cfg, *args))
    assert out["seed_active"][0].sum() == 0        # floor(9 * 0.1) = 0 seeds: too few
    assert out["status"][0] == st.TOO_FEW_MATCHES and not out["valid"][0]
    m.ratio, m.nms_radius = 0.25, 0.05
    ref = _official_test(m, src, dst)
    out = jax.device_get(_apply(var, P.PointDSCConfig(**{**cfg.to_dict(), "ratio": 0.25}),
                                *args))
    assert out["seed_active"][0].sum() == 2
    np.testing.assert_array_equal(out["seeds"][0, :2], ref["seeds"][0].numpy())
    np.testing.assert_array_equal(out["labels"][0][:9], ref["final_labels"][0].numpy() > 0)
    np.testing.assert_allclose(out["T_raw"][0], ref["final_trans"][0].numpy(), atol=1e-5)
    # min_seeds 2 at ratio 0.1: the two best NMS seeds, i.e. the official run at ratio 0.25
    more = jax.device_get(_apply(var, P.PointDSCConfig(**{**cfg.to_dict(), "min_seeds": 2}),
                                 *args))
    assert more["seed_active"][0].sum() == 2
    np.testing.assert_array_equal(more["seeds"][0, :2], ref["seeds"][0].numpy())
    np.testing.assert_allclose(more["T_raw"][0], ref["final_trans"][0].numpy(), atol=1e-5)


def test_too_few_for_pointdsc_is_too_few_matches_not_missing_depth():
    # 6 matches with depth on both sides: enough for RANSAC, too few for PointDSC (k + 1 = 11)
    from singref6d_jax.correspondence import pose_from_matches
    from singref6d_jax.matching.padded import Matches

    m = _official(SMALL, seed=6)
    var, cfg = _ours(m)
    r = np.random.default_rng(0)
    uv = np.zeros((32, 2), np.float32)
    uv[:6] = r.uniform(10, 50, (6, 2))
    valid = np.arange(32) < 6
    mt = Matches(jnp.asarray(uv), jnp.asarray(uv), jnp.ones(32), jnp.asarray(valid))
    depth = jnp.full((64, 64), 0.5)
    K = jnp.asarray([[60.0, 0, 32], [0, 60.0, 32], [0, 0, 1]])

    def register(s, d, ok):
        return jax.tree_util.tree_map(lambda a: a[0], P.apply(var, cfg, s[None], d[None],
                                                              ok[None]))

    out = pose_from_matches(jax.random.PRNGKey(0), mt, depth, depth, K, K, jnp.eye(4),
                            register=register)
    assert int(out.solve.status) == st.TOO_FEW_MATCHES and not bool(out.solve.valid)
    ransac_out = pose_from_matches(jax.random.PRNGKey(0), mt, depth, depth, K, K, jnp.eye(4))
    assert bool(ransac_out.solve.valid)              # the same 6 matches carry a RANSAC pose
