"""Training PointDSC (issue #30, singref6d_jax.train.registration): the masked losses equal
the official ones (testing/references.py, torch float64) in value and gradient, with every
slot valid and with padded slots ignored; a hypothesis property of the loss math under jit;
the synthetic correspondence sets carry labels consistent with their ground-truth pose; the
augmentation keeps the labels; a short run on a tiny fixed set lowers the loss and exports
weights P.load reads; an Orbax resume continues bit for bit (4 steps = 2 + resume + 2)."""

import json

import numpy as np
import pytest
from hypothesis import given, settings, strategies as hst

import jax
import jax.numpy as jnp

from singref6d_jax.models import pointdsc as P
from singref6d_jax.train.registration import data as D
from singref6d_jax.train.registration import losses as L
from singref6d_jax.train.registration.config import (RegistrationTrainConfig,
                                                     config_from_dict, config_to_dict)
from singref6d_jax.train.registration.loop import make_lr_schedule, run

torch = pytest.importorskip("torch")
from testing import references as R  # noqa: E402

TINY = P.PointDSCConfig(num_layers=2, num_channels=16, k=8)


def _close(a, b, rtol=1e-5):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    scale = max(float(np.abs(b).max()), 1e-12)
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * scale)


def _rand_rot(rng):
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _loss_inputs(seed, B=3, N=12):
    rng = np.random.default_rng(seed)
    logits = rng.normal(size=(B, N)) * 2
    labels = rng.random((B, N)) < 0.4
    M = rng.random((B, N, N))
    M = 0.5 * (M + M.transpose(0, 2, 1))
    M[:, np.arange(N), np.arange(N)] = 0
    src = rng.normal(size=(B, N, 3)) * 0.5
    T = np.tile(np.eye(4), (B, 1, 1))
    for b in range(B):
        T[b, :3, :3] = _rand_rot(rng)
        T[b, :3, 3] = rng.normal(size=3)
    dst = np.einsum("bij,bnj->bni", T[:, :3, :3], src) + T[:, None, :3, 3]
    dst = dst + rng.normal(size=dst.shape) * 0.05
    trans = T + rng.normal(size=T.shape) * 0.02
    trans[:, 3] = [0, 0, 0, 1]
    return logits, labels, M, src, dst, trans


def _jax_grads(logits, labels, M, src, dst, trans, valid, balanced):
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    cls, g_cls = jax.value_and_grad(lambda x: L.classification_loss(x, labels, valid, balanced))(
        f32(logits))
    sm, g_sm = jax.value_and_grad(lambda m: L.spectral_matching_loss(m, labels, valid, balanced))(
        f32(M))
    tr, g_tr = jax.value_and_grad(lambda t: L.transformation_loss(t, src, dst, logits, valid))(
        f32(trans))
    return (cls, g_cls), (sm, g_sm), (tr, g_tr)


@pytest.mark.parametrize("balanced", [False, True])
def test_losses_equal_official_all_valid(balanced):
    logits, labels, M, src, dst, trans = _loss_inputs(0)
    (cls, g_cls), (sm, g_sm), (tr, g_tr) = _jax_grads(logits, labels, M, src, dst, trans, None,
                                                      balanced)
    tl = torch.tensor(logits, requires_grad=True)
    tM = torch.tensor(M, requires_grad=True)
    tt = torch.tensor(trans, requires_grad=True)
    gt = torch.tensor(labels.astype(np.float64))
    rc = R.pointdsc_classification_loss(tl, gt, balanced)
    rs = R.pointdsc_spectral_matching_loss(tM, gt, balanced)
    rt = R.pointdsc_transformation_loss(tt, torch.tensor(src), torch.tensor(dst),
                                        torch.tensor(logits))
    (rc + rs + rt).backward()
    _close(cls, rc.item())
    _close(sm, rs.item())
    _close(tr, rt.item())
    _close(g_cls, tl.grad.numpy())
    _close(g_sm, tM.grad.numpy())
    _close(g_tr, tt.grad.numpy())


@pytest.mark.parametrize("balanced", [False, True])
def test_losses_ignore_padded_slots(balanced):
    """Padded slots (scattered, junk values) change nothing: the masked losses equal the
    official ones on the valid slots alone (the batch-level means combine as the module
    docstring says), their gradients there equal torch's and vanish at the padded slots."""
    logits, labels, M, src, dst, trans = _loss_inputs(1, B=3, N=14)
    rng = np.random.default_rng(5)
    valid = rng.random(logits.shape) < 0.7
    valid[:, :3] = True
    labels = labels & valid | (~valid & (rng.random(valid.shape) < 0.5))  # junk labels
    logits[2, valid[2]] = -np.abs(logits[2, valid[2]])       # a pair with no predicted inlier
    (cls, g_cls), (sm, g_sm), (tr, g_tr) = _jax_grads(logits, labels, M, src, dst, trans,
                                                      valid, balanced)
    g_cls, g_sm, g_tr = map(np.asarray, (g_cls, g_sm, g_tr))
    assert np.all(g_cls[~valid] == 0)
    assert np.all(g_sm[~(valid[:, :, None] & valid[:, None, :])] == 0)

    tl = [torch.tensor(logits[b, valid[b]], requires_grad=True) for b in range(3)]
    tM = [torch.tensor(M[b][np.ix_(valid[b], valid[b])], requires_grad=True) for b in range(3)]
    tt = torch.tensor(trans, requires_grad=True)
    gts = [torch.tensor(labels[b, valid[b]].astype(np.float64)) for b in range(3)]
    rc = R.pointdsc_classification_loss(torch.cat(tl)[None], torch.cat(gts)[None], balanced)
    per = [R.pointdsc_spectral_matching_loss(tM[b][None], gts[b][None], balanced)
           for b in range(3)]
    if balanced:
        rs = sum(per) / 3
    else:
        n2 = [float(valid[b].sum()) ** 2 for b in range(3)]
        rs = sum(p * n for p, n in zip(per, n2)) / sum(n2)
    rt = sum(R.pointdsc_transformation_loss(
        tt[b:b + 1], torch.tensor(src[b:b + 1, valid[b]]), torch.tensor(dst[b:b + 1, valid[b]]),
        torch.tensor(logits[b:b + 1, valid[b]])) for b in range(3)) / 3
    (rc + rs + rt).backward()
    _close(cls, rc.item())
    _close(sm, rs.item())
    _close(tr, rt.item())
    for b in range(3):
        _close(g_cls[b, valid[b]], tl[b].grad.numpy())
        _close(g_sm[b][np.ix_(valid[b], valid[b])], tM[b].grad.numpy())
    _close(g_tr, tt.grad.numpy())
    assert np.all(g_tr[2] == 0)


_jit_losses = jax.jit(lambda x, y, m, v: (L.classification_loss(x, y, v, False),
                                          L.classification_loss(x, y, v, True),
                                          L.spectral_matching_loss(m, y, v, False),
                                          L.spectral_matching_loss(m, y, v, True)))


@settings(max_examples=20, deadline=None, derandomize=True)
@given(n=hst.integers(2, 6), pad=hst.integers(1, 3), seed=hst.integers(0, 2 ** 16))
def test_losses_property_padding_and_permutation(n, pad, seed):
    """Under jit: appending padded slots with arbitrary values, or permuting the slots, leaves
    every loss unchanged; the unbalanced BCE is the mean of softplus terms; the losses are
    >= 0."""
    rng = np.random.default_rng(seed)
    B = 2
    x = rng.normal(size=(B, n)).astype(np.float32) * 3
    y = rng.random((B, n)) < 0.5
    m = rng.random((B, n, n)).astype(np.float32)
    v = np.ones((B, n), bool)
    base = [float(a) for a in _jit_losses(x, y, m, v)]
    assert min(base) >= 0
    ref = np.mean(np.where(y, np.logaddexp(0, -x), np.logaddexp(0, x)))
    np.testing.assert_allclose(base[0], ref, rtol=1e-5)
    xp = np.concatenate([x, rng.normal(size=(B, pad)).astype(np.float32) * 50], 1)
    yp = np.concatenate([y, rng.random((B, pad)) < 0.5], 1)
    mp = rng.random((B, n + pad, n + pad)).astype(np.float32) * 9
    mp[:, :n, :n] = m
    vp = np.concatenate([v, np.zeros((B, pad), bool)], 1)
    perm = rng.permutation(n + pad)
    for args in ((xp, yp, mp, vp),
                 (xp[:, perm], yp[:, perm], mp[:, perm][:, :, perm], vp[:, perm])):
        got = [float(a) for a in _jit_losses(*args)]
        np.testing.assert_allclose(got, base, rtol=2e-6, atol=1e-7)


def test_registration_metrics_thresholds():
    T = np.tile(np.eye(4, dtype=np.float32), (3, 1, 1))
    G = T.copy()
    G[1, :3, 3] = [0.02, 0, 0]                       # 2 cm: within 3 cm, not within 1 cm
    G[2, :3, :3] = D.random_rotation(jax.random.PRNGKey(0), 1, 1.0, 3)[0]
    r = L.registration_metrics(T, G, 15.0, 0.03)
    s = L.registration_metrics(T, G, 5.0, 0.01)
    assert np.asarray(r["ok"])[:2].tolist() == [True, True]
    assert np.asarray(s["ok"])[:2].tolist() == [True, False]
    assert float(r["re"][2]) > 15 or float(r["te"][2]) > 0.03 or bool(r["ok"][2])


# ---------------------------------------------------------------------------- data

@pytest.fixture(scope="module")
def tiny_set():
    cfg = D.CorrespondenceConfig(num_slots=64, hw=(240, 320), crop_size=128, min_matches=1,
                                 noisy_fraction=0.5)
    arrays, stats = D.make_split(5, cfg, D.TRAIN_SEED)
    return cfg, arrays, stats


def test_data_labels_consistent_with_gt_pose(tiny_set):
    from singref6d_jax.evaluate.pairs import render_spec

    cfg, a, stats = tiny_set
    assert stats["samples"] >= 3 and a["src"].shape[1:] == (64, 3)
    specs = D.pair_specs(5, D.TRAIN_SEED)
    for i in range(len(a["src"])):
        k = int(a["pair_index"][i])
        q, r, _ = render_spec(specs[k], cfg.hw)
        T = r.T_m2c.astype(np.float64) @ np.linalg.inv(q.T_m2c.astype(np.float64))
        np.testing.assert_allclose(a["T"][i], T, atol=1e-6)
        v = a["valid"][i]
        assert int(v.sum()) == int(a["num_valid"][i]) >= 1
        assert not a["labels"][i][~v].any() and not a["src"][i][~v].any()
        res = np.linalg.norm(a["src"][i] @ T[:3, :3].T + T[:3, 3] - a["dst"][i], axis=-1)
        np.testing.assert_array_equal(a["labels"][i], v & (res < cfg.inlier_threshold_m))
        # src are query-camera points in front of the camera, on the object (~0.4-0.55 m)
        assert np.all((a["src"][i][v, 2] > 0.3) & (a["src"][i][v, 2] < 0.7))
    lab = P.inlier_labels(jnp.asarray(a["T"]), a["src"], a["dst"], a["valid"],
                          P.PointDSCConfig())
    np.testing.assert_array_equal(np.asarray(lab), a["labels"])
    exact = ~a["noisy"]
    if exact.any():   # exact depth: the inliers sit within a few mm of their match
        assert a["labels"][exact].sum() > 0


def test_data_reproducible_and_roundtrip(tiny_set, tmp_path):
    cfg, a, _ = tiny_set
    b, _ = D.make_split(2, cfg, D.TRAIN_SEED)
    n = len(b["src"])
    for k in D.SAMPLE_KEYS:
        np.testing.assert_array_equal(b[k], a[k][:n])
    data = {"train": a, "val": b, "meta": {"format": D._FORMAT, "config": cfg.to_dict()}}
    path = D.save_dataset(tmp_path / "set.npz", data)
    back = D.load_dataset(path)
    assert D.dataset_id(back) == D.dataset_id(data)
    with pytest.raises(ValueError, match="outside"):
        D.pair_specs(3, 2)


def test_augment_keeps_labels_and_rigidity(tiny_set):
    _, a, _ = tiny_set
    batch = {k: jnp.asarray(a[k]) for k in ("src", "dst", "valid", "T")}
    aug = D.augment(jax.random.PRNGKey(3), batch, D.AugmentConfig(jitter=0.0))
    R_ = np.asarray(aug["T"][:, :3, :3], np.float64)
    np.testing.assert_allclose(R_ @ R_.transpose(0, 2, 1), np.tile(np.eye(3), (len(R_), 1, 1)),
                               atol=1e-5)
    lab = np.asarray(D.gt_labels(aug["T"], aug["src"], aug["dst"], aug["valid"], 0.01))
    assert (lab != a["labels"]).sum() <= 1            # float32 rounding at the threshold only
    out = D.augment(jax.random.PRNGKey(4), batch, D.AugmentConfig(
        rotation=0.0, axes=0, translation=0.0, jitter=0.0, swap=False, outlier_fraction=0.5))
    nv, nv2 = a["valid"].sum(-1), np.asarray(out["valid"]).sum(-1)
    np.testing.assert_array_equal(nv2, np.minimum(nv + np.floor(0.5 * nv), 64))
    np.testing.assert_array_equal(np.asarray(out["valid"])[a["valid"]], True)


# ---------------------------------------------------------------------------- training

def _synthetic_set(seed, S=8, N=32, inlier=0.6):
    """Random rigid correspondence sets (no rendering): ``inlier`` of the slots follow the
    pose within 2 mm, the rest are random; a few padded slots per sample."""
    rng = np.random.default_rng(seed)
    src = rng.uniform(-0.05, 0.05, (S, N, 3)) + [0, 0, 0.45]
    T = np.tile(np.eye(4), (S, 1, 1))
    dst = np.empty_like(src)
    for s in range(S):
        T[s, :3, :3] = _rand_rot(rng)
        T[s, :3, 3] = rng.normal(size=3) * 0.05
        dst[s] = src[s] @ T[s, :3, :3].T + T[s, :3, 3] + rng.normal(size=(N, 3)) * 0.001
    out = rng.random((S, N)) > inlier
    dst[out] = rng.uniform(-0.05, 0.05, (int(out.sum()), 3)) + [0, 0, 0.45]
    valid = np.ones((S, N), bool)
    valid[:, -3:] = False
    src, dst = np.where(valid[..., None], src, 0), np.where(valid[..., None], dst, 0)
    arrays = {"src": src.astype(np.float32), "dst": dst.astype(np.float32), "valid": valid,
              "T": T.astype(np.float32)}
    arrays["labels"] = np.asarray(D.gt_labels(arrays["T"], arrays["src"], arrays["dst"], valid,
                                              0.01))
    for k, v in (("noisy", False), ("sift_ratio", 0.8), ("angle_deg", 0.0), ("num_valid", N - 3)):
        arrays[k] = np.full((S,), v)
    arrays["pair_index"] = np.arange(S)
    return arrays


@pytest.fixture(scope="module")
def tiny_data():
    return {"train": _synthetic_set(0), "val": _synthetic_set(1, S=3),
            "meta": {"format": D._FORMAT}}


def _cfg(out, **kw):
    base = dict(model=TINY, batch_size=4, epochs=20, out_dir=str(out), log_every=1,
                eval_every=0, eval_at_start=False, keep_last=2)
    base.update(kw)
    return RegistrationTrainConfig(**base)


def test_training_lowers_loss_and_exports(tiny_data, tmp_path):
    cfg = _cfg(tmp_path / "run", lr=3e-3, augment=D.AugmentConfig.none(), epochs=10)
    res = run(cfg, tiny_data)
    losses = [l for _, l in res.losses]
    assert len(losses) == 20 and None not in losses
    assert np.mean(losses[-4:]) < 0.8 * np.mean(losses[:4])
    out = tmp_path / "run"
    curves = json.loads((out / "curves.json").read_text())
    assert len(curves) == 10 and curves[-1]["val_rr"] == res.eval["rr"]
    assert curves[-1]["train_loss"] < curves[0]["train_loss"]
    assert curves[1]["lr"] == pytest.approx(3e-3 * 0.99)
    v, mcfg = P.load(out / "pointdsc_final.npz")
    assert mcfg == TINY
    for a, b in zip(jax.tree_util.tree_leaves(v["params"]),
                    jax.tree_util.tree_leaves(res.state["params"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    P.load(out / "pointdsc_best.npz")
    assert config_from_dict(json.loads((out / "config.json").read_text())) == cfg
    assert config_from_dict(config_to_dict(cfg)) == cfg


def test_resume_is_bit_identical(tiny_data, tmp_path):
    full = run(_cfg(tmp_path / "full", max_steps=4), tiny_data)
    part = run(_cfg(tmp_path / "part", max_steps=2), tiny_data)
    assert part.summary["step"] == 2
    rest = run(_cfg(tmp_path / "part", max_steps=4), tiny_data)
    assert rest.summary["resumed_from"] == 2
    assert [l for _, l in part.losses + rest.losses] == [l for _, l in full.losses]
    a = jax.tree_util.tree_leaves(jax.device_get(full.state))
    b = jax.tree_util.tree_leaves(jax.device_get(rest.state))
    assert len(a) == len(b)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    with pytest.raises(ValueError, match="batch_size"):
        run(_cfg(tmp_path / "part", max_steps=6, batch_size=2), tiny_data)


def test_lr_schedule_per_epoch():
    sched = make_lr_schedule(RegistrationTrainConfig(), steps_per_epoch=5)
    assert float(sched(0)) == pytest.approx(1e-4) and float(sched(4)) == pytest.approx(1e-4)
    assert float(sched(5)) == pytest.approx(0.99e-4) and float(sched(12)) == pytest.approx(
        1e-4 * 0.99 ** 2)


def test_committed_checkpoint_loads():
    """benchmarks/checkpoints/pointdsc_synthetic.npz (benchmarks/RESULTS.md, PointDSC): small,
    read by P.load, the release architecture, trained on the seeds outside the evaluation's."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks/checkpoints/pointdsc_synthetic.npz"
    assert path.exists(), f"{path}: the committed checkpoint is missing"
    assert path.stat().st_size < 10 * 2 ** 20
    variables, cfg = P.load(path)
    assert (cfg.num_layers, cfg.num_channels, cfg.k) == (12, 128, 40)
    side = json.loads(path.with_suffix(".json").read_text())
    seeds = side["config"]["extra"]["trained"]["data_seeds"]
    assert not set(seeds.values()) & set(D.EVAL_SEEDS)
