"""Tests of the token-scaler fine-tuning loop (singref6d_jax.train).

Mechanics are tested with the tiny stand-in model (same {"depth", "scaler"} layout as
SingRefDepth) on 56x70 synthetic frames; every run, here and in the subprocesses, shares the
session's JAX persistent compilation cache (tests/conftest.py, through the environment), so
the identical train step is compiled once. Not a folder of this module's own: JAX opens its
cache once per process and the folder's path is part of each cache key, so after a switch
nothing compiled before it (other files, this process) or elsewhere (a subprocess) matches.
"""
import json
import math
import os
import re
import runpy
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from singref6d_jax.data.base import DepthDataset, MissingFileError
from singref6d_jax.data.synthetic import default_intrinsics
from singref6d_jax.data.synthetic_dataset import SyntheticSource, synthetic_depth_dataset
from singref6d_jax.losses import DepthLossConfig
from singref6d_jax.train import (Checkpointer, Prefetcher, TrainConfig, batch_order,
                                 build_datasets, build_model, config_from_dict, config_to_dict,
                                 flip_batch, load_batch, main, make_lr_schedule, make_trainer,
                                 merge_params, parse_args, partition_params, run, tiny_model)

REPO = Path(__file__).resolve().parents[1]
H, W, B = 56, 70, 4


def _cfg(out_dir, **kw):
    base = dict(model="tiny", dataset="synthetic", height=H, width=W, synthetic_scenes=5,
                synthetic_frames=4, batch_size=B, epochs=8, warmup_epochs=1.0, lr=5e-3,
                log_every=1, eval_every=4, ckpt_every=0, keep_last=3, flip=True,
                progress=False, num_workers=2, out_dir=str(out_dir))
    base.update(kw)
    return TrainConfig.create(**base)


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def _jsonl(path):
    with open(path) as fh:
        return [json.loads(line) for line in fh if line.strip()]


def _subprocess_env(xla_flags=""):
    """This process's environment for a training subprocess: the suite's XLA flags
    (tests/conftest.py; the same compiler settings, so the same programs and results) plus
    ``xla_flags``, and the repository on the import path."""
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + xla_flags).strip()
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """The uninterrupted reference run: 8 epochs x 4 steps of batch 4."""
    out = tmp_path_factory.mktemp("full_run")
    cfg = _cfg(out, eval_at_start=True)
    model = build_model(cfg)   # what run(cfg) builds; built here to keep its initial params
    init_np = jax.tree.map(np.asarray, model.params)
    res = run(cfg, model=model)
    return {"cfg": cfg, "res": res, "init": init_np, "out": out}


# ------------------------------------------------------------------ learning & freezing
def test_loss_falls_on_synthetic_data(full_run):
    res = full_run["res"]
    losses = [l for _, l in res.losses]
    assert len(losses) == 32 and all(l is not None and math.isfinite(l) for l in losses)
    first, last = np.mean(losses[:4]), np.mean(losses[-4:])
    assert last < 0.75 * first, (first, last)
    rows = _jsonl(full_run["out"] / "metrics.jsonl")
    ev = [r for r in rows if r["kind"] == "eval"]
    assert [r["step"] for r in ev] == [0, 16, 32]
    # the trained scalers beat the frozen stand-in on the held-out scene
    assert ev[-1]["all/abs_rel"] < ev[0]["all/abs_rel"]
    assert ev[-1]["all/rmse"] < ev[0]["all/rmse"]


def test_frozen_params_bit_identical_and_scalers_move(full_run):
    res, init = full_run["res"], full_run["init"]
    assert set(res.frozen) == {"depth"}
    a = jax.tree_util.tree_flatten_with_path(res.frozen)[0]
    b = jax.tree_util.tree_flatten_with_path({"depth": init["depth"]})[0]
    assert [p for p, _ in a] == [p for p, _ in b]
    for (p, x), (_, y) in zip(a, b):
        x = np.asarray(x)
        assert x.dtype == y.dtype and x.shape == y.shape and np.array_equal(x, y), p
    moved = [not np.array_equal(np.asarray(x), y) for x, y in
             zip(_leaves(res.state["params"]["scaler"]), _leaves(init["scaler"]))]
    assert all(moved)


def test_only_scaler_leaves_in_optimizer_state_and_checkpoints(full_run):
    import orbax.checkpoint as ocp

    res, init = full_run["res"], full_run["init"]
    n_scaler = sum(x.size for x in _leaves(init["scaler"]))
    n_depth = sum(x.size for x in _leaves(init["depth"]))
    assert n_depth > n_scaler  # the test would not tell them apart otherwise
    flat = jax.tree_util.tree_flatten_with_path(res.state["opt_state"])[0]
    big = [(jax.tree_util.keystr(p), np.asarray(x)) for p, x in flat if np.ndim(x) > 0]
    # AdamW: first and second moments of each trainable leaf, nothing else
    assert sum(x.size for _, x in big) == 2 * n_scaler
    assert all("'scaler'" in p and "'depth'" not in p for p, _ in big), [p for p, _ in big]
    assert set(res.state["params"]) == {"scaler"}

    ckdir = full_run["out"] / "checkpoints"
    steps = sorted(int(d) for d in os.listdir(ckdir) if d.isdigit())
    assert steps == [24, 28, 32]  # keep_last=3, one checkpoint per epoch of 4 steps
    raw = ocp.StandardCheckpointer().restore(ckdir / "32" / "state")
    keys = [jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(raw)[0]]
    assert keys and not any("depth" in k for k in keys)
    n_saved = sum(np.size(x) for x in jax.tree_util.tree_leaves(raw))
    assert n_saved <= 3 * n_scaler + 16  # params + 2 moments + a few scalars
    with np.load(full_run["out"] / "scaler.npz", allow_pickle=False) as z:
        assert z.files and all(k.startswith("scaler/") for k in z.files)


def test_run_artifacts(full_run):
    out, cfg = full_run["out"], full_run["cfg"]
    saved = json.loads((out / "config.json").read_text())
    assert config_from_dict(saved) == cfg
    rows = _jsonl(out / "metrics.jsonl")
    train = [r for r in rows if r["kind"] == "train"]
    assert [r["step"] for r in train] == list(range(1, 33))
    assert all(r["nonfinite_skips"] == 0 for r in train)
    assert train[0]["lr"] == pytest.approx(5e-3 / 4, rel=1e-6)     # warm-up step 1 of 4
    csv_lines = (out / "train_log.csv").read_text().strip().splitlines()
    assert len(csv_lines) == 33 and csv_lines[0].startswith("kind,step,epoch,loss")
    ev_header = (out / "eval_log.csv").read_text().splitlines()[0].split(",")
    for k in ("delta_1.05", "delta_1.10", "delta_1.25", "rmse", "log10", "abs_rel", "sq_rel",
              "mae"):
        assert f"all/{k}" in ev_header and f"obj/{k}" in ev_header
    assert (out / "loss_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["step"] == 32 and summary["updates"] == 32
    assert summary["train_ds_stats"]["frames"] == 16 and summary["eval_frames"] == 4


# --------------------------------------------------------------- resume & interrupted save
KILL_SCRIPT = r"""
import json, os, pathlib, re, signal, sys
import jax
jax.config.update("jax_default_matmul_precision", "highest")
from singref6d_jax.train import config_from_dict, run
cfg = config_from_dict(json.loads({cfg!r}))
pat = re.compile(r"^8\.orbax-checkpoint-tmp")
def _guard(orig):
    def rename(src, dst, *a, **k):
        if pat.match(os.path.basename(os.fspath(src))):
            os.kill(os.getpid(), signal.SIGKILL)   # die in the middle of saving step 8
        return orig(src, dst, *a, **k)
    return rename
os.rename = _guard(os.rename)
pathlib.Path.rename = _guard(pathlib.Path.rename)
run(cfg)
print("NOT KILLED")
"""


def test_killed_mid_save_then_resume_reproduces_uninterrupted_run(full_run, tmp_path):
    ref = full_run["res"]
    out = tmp_path / "killed"
    cfg = _cfg(out, eval_at_start=True)
    code = KILL_SCRIPT.format(cfg=json.dumps(config_to_dict(cfg)))
    p = subprocess.run([sys.executable, "-c", code], env=_subprocess_env(), cwd=tmp_path,
                       capture_output=True, text=True, timeout=400)
    assert p.returncode == -signal.SIGKILL, (p.returncode, p.stdout[-2000:], p.stderr[-4000:])
    names = sorted(os.listdir(out / "checkpoints"))
    assert "4" in names and "8" not in names, names
    assert any(re.match(r"^8\.orbax-checkpoint-tmp", n) for n in names), names
    killed_rows = [r for r in _jsonl(out / "metrics.jsonl") if r["kind"] == "train"]
    assert [r["step"] for r in killed_rows] == list(range(1, 9))
    assert [r["loss"] for r in killed_rows] == [l for _, l in ref.losses[:8]]

    res = run(cfg)  # resume from the last complete checkpoint (step 4)
    assert res.summary["resumed_from"] == 4
    assert res.losses == ref.losses[4:]            # exact, step for step
    for x, y in zip(_leaves(res.state), _leaves(ref.state)):
        assert np.array_equal(x, y)
    rows = [r for r in _jsonl(out / "metrics.jsonl") if r["kind"] == "train"]
    assert [r["step"] for r in rows] == list(range(1, 33))   # killed rows 5..8 replaced
    assert [r["loss"] for r in rows] == [l for _, l in ref.losses]
    ev = [r["step"] for r in _jsonl(out / "metrics.jsonl") if r["kind"] == "eval"]
    assert ev == [0, 16, 32]


def test_restore_skips_incomplete_step_directory(tmp_path):
    """A non-atomic filesystem can leave a final-looking step directory half written."""
    d = tmp_path / "ck"
    ck = Checkpointer(d, keep_last=5)
    s1 = {"params": {"w": jnp.arange(3.0)}, "step": jnp.int32(1)}
    s2 = {"params": {"w": jnp.arange(3.0) * 2}, "step": jnp.int32(2)}
    assert ck.save(1, s1, {"step": 1}) and ck.save(2, s2, {"step": 2})
    assert not ck.save(2, s2, {"step": 2})   # an existing step is not overwritten
    ck.close()
    shutil.copytree(d / "2", d / "3")
    shutil.rmtree(d / "3" / "state")
    (d / "3" / "state").mkdir()
    (d / "5.orbax-checkpoint-tmp-1").mkdir()
    ck = Checkpointer(d, keep_last=5)
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), s1)
    with pytest.warns(RuntimeWarning, match="step 3"):
        state, meta, step = ck.restore_latest(abstract)
    assert step == 2 and meta["step"] == 2
    assert np.array_equal(np.asarray(state["params"]["w"]), [0.0, 2.0, 4.0])
    assert [s for s, _ in ck.restore_errors] == [3]
    ck.close()


def test_resume_refuses_a_different_setup(full_run, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(full_run["out"], out)
    with pytest.raises(ValueError, match="batch_size"):
        run(_cfg(out, batch_size=2))
    with pytest.raises(ValueError, match="--no-resume"):
        run(_cfg(out, resume=False))


class _InterruptAfter:
    """A dataset wrapper that raises ``KeyboardInterrupt`` (as Ctrl-C in a loader would)
    from its ``n + 1``-th frame read on, counted over the loader threads."""

    def __init__(self, ds, n):
        self.ds, self.n, self.stats = ds, n, ds.stats
        self.calls = 0
        self.lock = threading.Lock()

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, i):
        with self.lock:
            self.calls += 1
            c = self.calls
        if c > self.n:
            raise KeyboardInterrupt
        return self.ds[i]


def test_ctrl_c_checkpoints_the_last_completed_step_and_resumes_exactly(full_run, tmp_path):
    ref = full_run["res"]
    out = tmp_path / "ctrl_c"
    cfg = _cfg(out, eval_at_start=True)
    train, test = build_datasets(cfg)
    with pytest.raises(KeyboardInterrupt):
        run(cfg, train_ds=_InterruptAfter(train, 6 * B), eval_ds=test)  # batch 7 fails
    steps = sorted(int(d) for d in os.listdir(out / "checkpoints") if d.isdigit())
    assert steps == [4, 6]     # epoch end 4, then the interrupt's checkpoint of step 6
    rows = [r for r in _jsonl(out / "metrics.jsonl") if r["kind"] == "train"]
    assert [r["step"] for r in rows] == list(range(1, 7))
    assert [r["loss"] for r in rows] == [l for _, l in ref.losses[:6]]

    res = run(cfg, train_ds=train, eval_ds=test)
    assert res.summary["resumed_from"] == 6
    assert res.losses == ref.losses[6:]
    for x, y in zip(_leaves(res.state), _leaves(ref.state)):
        assert np.array_equal(x, y)


def test_interrupt_never_saves_a_donated_state(small_trainer, tmp_path):
    """On accelerators the step consumes (donates) its input state; an interrupt that lands
    after the dispatch must not try to save those buffers. Donation is simulated here by
    deleting a buffer, which is what donation does (CPU steps do not donate)."""
    from singref6d_jax.train.loop import _save_on_interrupt

    tr, trainable, frozen = small_trainer
    ck = Checkpointer(tmp_path / "ck")
    meta = {"steps_per_epoch": 4}
    state = tr.init_state(trainable)
    state, _ = tr.train_step(state, frozen, tr.shard_batch(_batch((28, 42), 0), 2))
    assert _save_on_interrupt(ck, state, meta, {}) == 1      # a live state: saved at its step
    ck.wait()
    donated = tr.init_state(trainable)
    jax.tree_util.tree_leaves(donated["params"])[0].delete()
    with pytest.raises(KeyboardInterrupt, match=r"donated.*resumes from checkpoint step 1"):
        _save_on_interrupt(ck, donated, meta, {})
    ck2 = Checkpointer(tmp_path / "ck")
    assert ck2.steps() == [1]
    ck2.close()


# -------------------------------------------------------------------- step-level mechanics
def _mse(pred, batch):
    d = jnp.where(batch["valid"], pred - batch["depth"], 0.0)
    loss = jnp.sum(d * d) / jnp.maximum(jnp.sum(batch["valid"]), 1)
    return loss, {"mse": loss}


@pytest.fixture(scope="module")
def small_trainer():
    cfg = TrainConfig.create(model="tiny", batch_size=2, epochs=2, warmup_epochs=0.0,
                             lr=1e-2, height=28, width=42)
    spec = tiny_model(jax.random.PRNGKey(3))
    tr = make_trainer(spec.apply, _mse, None, cfg=cfg, steps_per_epoch=4)
    trainable, frozen = tr.partition(spec.params)
    return tr, trainable, tr.place_frozen(frozen)


def _batch(hw, seed=0, b=2):
    rng = np.random.default_rng(seed)
    h, w = hw
    K = np.tile(default_intrinsics((h, w))[None], (b, 1, 1))
    return {"rgb": rng.integers(0, 256, (b, h, w, 3), dtype=np.uint8),
            "depth": rng.uniform(0.4, 0.9, (b, h, w)).astype(np.float32),
            "valid": np.ones((b, h, w), bool), "obj_mask": rng.random((b, h, w)) < 0.3,
            "K": K.astype(np.float32)}


def test_train_step_traces_once_per_shape(small_trainer):
    tr, trainable, frozen = small_trainer
    state = tr.init_state(trainable)
    # the shared trainer's jit cache persists across tests and (28, 42) is the other tests'
    # shape (no third compile): counting starts after a first call at it; (14, 28) is new
    state, _ = tr.train_step(state, frozen, tr.shard_batch(_batch((28, 42), 0), 2))
    n0 = tr.train_step._cache_size()
    for s in range(1, 4):
        state, _ = tr.train_step(state, frozen, tr.shard_batch(_batch((28, 42), s), 2))
    assert tr.train_step._cache_size() == n0
    state, _ = tr.train_step(state, frozen, tr.shard_batch(_batch((14, 28)), 2))
    assert tr.train_step._cache_size() == n0 + 1
    state, _ = tr.train_step(state, frozen, tr.shard_batch(_batch((28, 42), 9), 2))
    assert tr.train_step._cache_size() == n0 + 1
    assert int(state["step"]) == 6


def test_nan_guard_skips_the_step(small_trainer):
    tr, trainable, frozen = small_trainer
    state = tr.init_state(trainable)
    before = [np.asarray(x) for x in jax.tree_util.tree_leaves(state)]
    bad = _batch((28, 42), 1)
    bad["depth"][0, 3, 4] = np.inf          # a valid pixel with infinite ground truth
    state, m = tr.train_step(state, frozen, tr.shard_batch(bad, 2))
    assert not bool(m["finite"])
    assert int(state["step"]) == 1 and int(state["nonfinite_skips"]) == 1
    assert int(state["updates"]) == 0
    before_params = _leaves(trainable)
    for x, y in zip(_leaves(state["params"]), before_params):
        assert np.array_equal(x, y)
    assert all(np.all(np.isfinite(x)) for x in _leaves(state["opt_state"]))
    state, m = tr.train_step(state, frozen, tr.shard_batch(_batch((28, 42), 2), 2))
    assert bool(m["finite"]) and int(state["updates"]) == 1
    assert int(state["nonfinite_skips"]) == 1
    assert any(not np.array_equal(x, y) for x, y in zip(_leaves(state["params"]),
                                                        before_params))
    assert all(np.all(np.isfinite(x)) for x in _leaves(state["params"]))
    assert len(before) == len(jax.tree_util.tree_leaves(state))


class _Poisoned:
    """A dataset wrapper whose item ``bad`` has an infinite depth at a valid pixel."""

    def __init__(self, ds, bad):
        self.ds, self.bad, self.stats = ds, bad, ds.stats

    def __len__(self):
        return len(self.ds)

    def __getitem__(self, i):
        it = dict(self.ds[i])
        if i == self.bad:
            d = it["depth"].copy()
            v = np.argwhere(it["valid"])[0]
            d[v[0], v[1]] = np.inf
            it["depth"] = d
        return it


def test_nan_guard_in_a_run_is_counted_and_logged(tmp_path):
    src = SyntheticSource(5, 4, hw=(H, W), seed=0, hole_fraction=0.02,
                          empty_frames=[(4, 0)])
    train = DepthDataset(src, "train", test_scenes=[4])
    test = DepthDataset(src, "test", test_scenes=[4])
    assert len(train) == 16 and test.stats["skipped_no_valid_depth"] == 1
    cfg = _cfg(tmp_path / "nan", max_steps=8)
    res = run(cfg, train_ds=_Poisoned(train, 5), eval_ds=test)
    assert res.summary["nonfinite_skips"] == 2 and res.summary["updates"] == 6
    assert res.summary["eval_ds_stats"]["skipped_no_valid_depth"] == 1
    assert res.summary["eval"]["all/images"] == 3
    skipped = [s for s, l in res.losses if l is None]
    assert len(skipped) == 2 and sum(s <= 4 for s in skipped) == 1   # once per epoch
    rows = [r for r in _jsonl(tmp_path / "nan" / "metrics.jsonl") if r["kind"] == "train"]
    assert [r["nonfinite_skips"] for r in rows][-1] == 2
    assert all(r["loss"] is None for r in rows if r["step"] in skipped)
    assert all(np.all(np.isfinite(x)) for x in _leaves(res.state["params"]))


# -------------------------------------------------------------------------- data parallel
DP_SCRIPT = r"""
import json, sys
import jax
import numpy as np
jax.config.update("jax_default_matmul_precision", "highest")
from singref6d_jax.train import TrainConfig, config_from_dict, make_trainer, run
assert jax.device_count() == 4, jax.devices()

def shards(tr):
    x = tr.shard_batch({"x": np.zeros((4, 3), np.float32)}, 4)["x"]
    return {"shards": sorted(int(s.data.shape[0]) for s in x.addressable_shards),
            "devices": len(x.sharding.device_set), "ndev": tr.num_devices}

r = run(config_from_dict(json.loads(sys.argv[1])))
out = {"losses": [l for _, l in r.losses],
       "params": [np.asarray(p).ravel().tolist()
                  for p in jax.tree_util.tree_leaves(r.state["params"])],
       "eval": r.eval, "run_ndev": r.summary["num_devices"], **shards(r.trainer)}
# num_devices=1 of the 4: the mesh run() builds from the config (make_trainer's default)
one = make_trainer(lambda p, x: x, cfg=TrainConfig.create(batch_size=4, num_devices=1),
                   steps_per_epoch=1)
print("RESULT" + json.dumps({"four": out, "one": shards(one)}))
"""


def test_four_devices_match_one_device(full_run, tmp_path):
    """The module's uninterrupted run (one device) repeated on a 4-device data mesh, in a
    subprocess (the CPU device count is fixed when a process starts)."""
    env = _subprocess_env("--xla_force_host_platform_device_count=4")
    env["JAX_PLATFORMS"] = "cpu"
    cfg = _cfg(tmp_path / "d4", eval_at_start=True, num_devices=4)
    p = subprocess.run([sys.executable, "-c", DP_SCRIPT, json.dumps(config_to_dict(cfg))],
                       env=env, cwd=tmp_path, capture_output=True, text=True, timeout=400)
    assert p.returncode == 0, p.stderr[-4000:]
    line = [l for l in p.stdout.splitlines() if l.startswith("RESULT")][-1]
    out = json.loads(line[len("RESULT"):])
    four, one, ref = out["four"], out["one"], full_run["res"]
    assert four["run_ndev"] == four["ndev"] == 4 and ref.summary["num_devices"] == 1
    assert four["devices"] == 4 and four["shards"] == [1, 1, 1, 1]
    assert one["ndev"] == 1 and one["devices"] == 1 and one["shards"] == [4]
    a, b = np.array(four["losses"]), np.array([l for _, l in ref.losses])
    assert a.shape == b.shape == (32,)
    assert np.max(np.abs(a - b)) / np.max(np.abs(b)) <= 1e-5
    ref_params = _leaves(ref.state["params"])
    assert len(four["params"]) == len(ref_params)
    for x, y in zip(four["params"], ref_params):
        x, y = np.array(x), y.ravel()
        assert np.max(np.abs(x - y)) / max(np.max(np.abs(y)), 1e-12) <= 1e-5
    # the training moved the params (otherwise equality would be vacuous)
    assert not np.allclose(b[0], b[-1])
    for k, v in ref.eval.items():
        assert abs(four["eval"][k] - v) <= 1e-5 * max(abs(v), 1.0), k


# --------------------------------------------------------------------- config, schedule, data
def test_paper_defaults_and_cli_overrides(tmp_path):
    c = TrainConfig()
    o, d = c.optim, c.data
    assert (o.lr, o.warmup_epochs, o.epochs, o.batch_size, d.height, d.width) == \
        (5e-4, 3.0, 80, 16, 480, 640)
    lc = c.loss
    assert isinstance(lc, DepthLossConfig)
    assert (lc.w_scale, lc.eta, lc.w_edge, lc.sigma, lc.w_norm, lc.w_reg, lc.berhu_alpha) == \
        (1.0, 0.2, 0.7, 1.0, 0.6, 0.5, 0.9)
    assert (d.d_min, d.d_max, o.weight_decay) == (0.3, 8.0, 0.01)

    # the former flat flags (README, scripts) still work as aliases
    cfg = parse_args(["--lr", "1e-3", "--batch-size", "8", "--weight_decay", "0.001",
                      "--flip", "--no-resume", "--dataset", "bop", "--model", "tiny"])
    assert (cfg.optim.lr, cfg.optim.batch_size, cfg.optim.weight_decay, cfg.data.flip,
            cfg.runtime.resume, cfg.data.dataset, cfg.model.name) == \
        (1e-3, 8, 0.001, True, False, "bop", "tiny")
    path = tmp_path / "c.json"
    path.write_text(json.dumps(config_to_dict(cfg)))
    saved = json.loads(path.read_text())
    assert saved["optim"]["lr"] == 1e-3 and saved["loss"]["berhu_c_frac"] == 0.1
    cfg2 = parse_args(["--config", str(path), "--epochs", "40"])
    assert cfg2.optim.epochs == 40 and cfg2.optim.lr == 1e-3 and cfg2.data.flip
    assert cfg2 == TrainConfig.create(lr=1e-3, batch_size=8, weight_decay=0.001, flip=True,
                                      resume=False, dataset="bop", model="tiny", epochs=40)
    with pytest.raises(ValueError, match="lr"):
        parse_args(["--lr", "-1"])
    with pytest.raises(ValueError, match="dataset"):
        TrainConfig.create(dataset="kitti")
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig.create(batch_size=0)
    with pytest.raises(ValueError, match="nonsense"):
        config_from_dict({"nonsense": 1})
    with pytest.raises(ValueError, match="optim.nonsense"):
        config_from_dict({"optim": {"nonsense": 1}})
    with pytest.raises(SystemExit):
        parse_args(["--no-such-flag", "1"])


def test_every_loss_setting_is_a_dotted_flag(tmp_path):
    """Dotted flags reach every group, including the loss settings the flat config lacked."""
    cfg = parse_args(["--loss.berhu_c_frac", "0.2", "--no-loss.reg_on_aligned",
                      "--optim.lr", "1e-4", "--data.height", "56", "--model.name", "tiny",
                      "--runtime.keep_last", "2", "--loss.w_edge", "0"])
    assert cfg.loss == DepthLossConfig(berhu_c_frac=0.2, reg_on_aligned=False, w_edge=0.0)
    assert (cfg.optim.lr, cfg.data.height, cfg.model.name, cfg.runtime.keep_last) == \
        (1e-4, 56, "tiny", 2)
    assert TrainConfig.create(lr=1e-4, height=56, model="tiny", keep_last=2,
                              **{"loss.berhu_c_frac": 0.2, "loss.reg_on_aligned": False,
                                 "loss.w_edge": 0.0}) == cfg
    # a flat (pre-nesting) config.json still loads
    old = tmp_path / "old.json"
    old.write_text(json.dumps({"lr": 2e-4, "model": "tiny", "w_reg": 0.25, "height": 56}))
    cfg2 = parse_args(["--config", str(old)])
    assert (cfg2.optim.lr, cfg2.model.name, cfg2.loss.w_reg, cfg2.data.height) == \
        (2e-4, "tiny", 0.25, 56)
    assert cfg2.loss.berhu_c_frac == 0.1 and cfg2.optim.epochs == 80
    with pytest.raises(ValueError, match="berhu_c_frac"):
        parse_args(["--loss.berhu_c_frac", "0"])
    with pytest.raises(ValueError, match=r"--config .*old2\.json.*unknown"):
        (tmp_path / "old2.json").write_text(json.dumps({"w_typo": 1}))
        parse_args(["--config", str(tmp_path / "old2.json")])


def test_help_documents_every_setting():
    from singref6d_jax.train.config import GROUPS, arg_parser

    text = arg_parser().format_help()
    for g, cls in GROUPS.items():
        for f in __import__("dataclasses").fields(cls):
            flag = f"--{g}.{f.name}"
            assert flag in text, flag
            # each flag carries a description from its group's docstring, not just a default
            entry = text.split(flag, 1)[1].split("\n  --", 1)[0]
            assert len(entry.replace("(default", "").split()) > 4, (flag, entry)


def test_process_wide_settings_belong_to_the_entry_point(tmp_path):
    """setup_process applies the compilation cache; run() leaves it alone and says so."""
    from singref6d_jax.train import RuntimeConfig, setup_process

    before = jax.config.jax_compilation_cache_dir
    d = str(tmp_path / "cc")
    try:
        cfg = _cfg(tmp_path / "out", compile_cache=d, batch_size=64)   # > the 16 frames
        with pytest.warns(RuntimeWarning, match="compile_cache"), \
                pytest.raises(ValueError, match="batch_size"):
            run(cfg)
        assert jax.config.jax_compilation_cache_dir == before
        setup_process(RuntimeConfig(compile_cache=d))
        assert jax.config.jax_compilation_cache_dir == d
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
    with pytest.raises(ValueError, match="runtime: got TrainConfig"):
        setup_process(TrainConfig())


def test_lr_schedule_warmup_then_cosine():
    cfg = TrainConfig.create(lr=1e-3, min_lr=1e-5, epochs=10, warmup_epochs=2.0)
    sched = make_lr_schedule(cfg.optim, steps_per_epoch=5)   # 10 warm-up of 50 updates
    lr = lambda c: float(sched(c))  # noqa: E731
    assert lr(0) == pytest.approx(1e-4, rel=1e-6)
    assert lr(4) == pytest.approx(5e-4, rel=1e-6)
    assert lr(9) == pytest.approx(1e-3, rel=1e-6)
    for c in (10, 25, 40):
        prog = (c + 1 - 10) / 40
        want = 1e-5 + 0.5 * (1e-3 - 1e-5) * (1 + math.cos(math.pi * prog))
        assert lr(c) == pytest.approx(want, rel=1e-5)
    assert lr(49) == pytest.approx(1e-5, rel=1e-5)
    assert lr(80) == pytest.approx(1e-5, rel=1e-5)
    with pytest.raises(ValueError, match="OptimConfig"):
        make_lr_schedule(cfg, steps_per_epoch=5)


def test_partition_merge_roundtrip():
    params = {"depth": {"a": np.ones(2), "b": {"c": np.zeros(3)}},
              "scaler": {"s": np.ones(1)}}
    tr, fr = partition_params(params)
    assert set(tr) == {"scaler"} and set(fr) == {"depth"}
    assert jax.tree.structure(merge_params(tr, fr)) == jax.tree.structure(params)
    tr2, fr2 = partition_params(params, r"^depth/b/")
    assert list(tr2) == ["depth"] and list(tr2["depth"]) == ["b"] and "b" not in fr2["depth"]
    with pytest.raises(ValueError, match="trainable_filter"):
        partition_params(params, lambda p: False)
    with pytest.raises(ValueError, match="both"):
        merge_params(tr, tr)


def test_flip_mirrors_backprojection():
    rng = np.random.default_rng(0)
    b = _batch((12, 20), 0, b=3)
    b["K"][:, 0, 2] = rng.uniform(7, 12, 3)
    b["K"][:, 0, 1] = rng.uniform(-0.5, 0.5, 3)
    flip = jnp.array([True, False, True])
    flip_jit = jax.jit(flip_batch)  # one program (eager, each op would compile one)
    f = flip_jit(b, flip)
    ff = jax.tree.map(np.asarray, flip_jit(f, flip))
    f = jax.tree.map(np.asarray, f)
    for k in ("rgb", "depth", "valid", "obj_mask"):
        assert np.array_equal(np.asarray(ff[k]), b[k]), k
    np.testing.assert_allclose(np.asarray(ff["K"]), b["K"], rtol=1e-6)
    assert np.array_equal(np.asarray(f["depth"][0]), b["depth"][0][:, ::-1])
    assert np.array_equal(np.asarray(f["depth"][1]), b["depth"][1])
    # pixel (v, u) of image 0 and its mirror (v, W-1-u) back-project to x and -x
    K, Kf = b["K"][0].astype(np.float64), np.asarray(f["K"][0], np.float64)
    for v, u in ((2, 3), (7, 15)):
        d = float(b["depth"][0, v, u])
        p = d * np.linalg.inv(K) @ [u, v, 1.0]
        q = float(f["depth"][0, v, 19 - u]) * np.linalg.inv(Kf) @ [19 - u, v, 1.0]
        np.testing.assert_allclose(q, [-p[0], p[1], p[2]], rtol=1e-5, atol=1e-6)


def test_batch_order_is_seeded_and_resizing_scales_K():
    o0 = batch_order(10, 3, seed=5, epoch=0)
    assert o0.shape == (3, 3) and len(set(o0.ravel())) == 9 and o0.max() < 10
    assert np.array_equal(o0, batch_order(10, 3, seed=5, epoch=0))
    assert not np.array_equal(o0, batch_order(10, 3, seed=5, epoch=1))
    ds = synthetic_depth_dataset("all", n_scenes=1, frames_per_scene=2, hw=(112, 140))
    batch = load_batch(ds, [0, 1, -1], (56, 70))
    assert batch["rgb"].shape == (3, 56, 70, 3) and batch["rgb"].dtype == np.uint8
    assert batch["depth"].shape == (3, 56, 70) and batch["valid"].dtype == bool
    np.testing.assert_allclose(batch["K"][0], default_intrinsics((56, 70)), rtol=1e-6)
    assert not batch["valid"][2].any()          # the padding frame has no valid pixel
    big = ds[0]
    assert np.array_equal(batch["depth"][0], big["depth"][1::2, 1::2])


def test_prefetcher_keeps_order_and_forwards_errors():
    assert list(Prefetcher(lambda: iter(range(7)), size=2)) == list(range(7))

    def boom():
        yield 1
        raise RuntimeError("loader failed on frame 2")

    it = iter(Prefetcher(boom, size=2))
    assert next(it) == 1
    with pytest.raises(RuntimeError, match="frame 2"):
        next(it)


@pytest.mark.parametrize("dataset", ["bop", "real275", "clearpose"])
def test_bad_dataset_path_names_the_missing_file(tmp_path, dataset):
    missing = tmp_path / "no_such_dataset"
    with pytest.raises(FileNotFoundError, match=re.escape(str(missing))):
        main(["--dataset", dataset, "--data-root", str(missing), "--out-dir",
              str(tmp_path / "out"), "--model", "tiny"])


def test_wrong_layout_names_the_missing_file(tmp_path):
    root = tmp_path / "tyol"
    root.mkdir()
    with pytest.raises(MissingFileError, match=re.escape(str(root / "test"))):
        main(["--dataset", "bop", "--data-root", str(root), "--out-dir",
              str(tmp_path / "out"), "--model", "tiny"])


def test_script_help_lists_flags(monkeypatch, capsys):
    # the script run as __main__ in this process: a fresh interpreter would add only its
    # start-up (~3 s of importing JAX) to what is tested here
    script = str(REPO / "scripts" / "train.py")
    monkeypatch.setattr(sys, "argv", [script, "--help"])
    with pytest.raises(SystemExit) as exit_:
        runpy.run_path(script, run_name="__main__")
    assert exit_.value.code == 0
    out = capsys.readouterr().out
    for flag in ("--weight-decay", "--warmup-epochs", "--grad-clip-norm", "--resume",
                 "--num-devices", "--distributed"):
        assert flag in out


# ------------------------------------------------------------------ the real depth model
def test_real_singref_depth_trains_only_the_scalers():
    """The trainer with SingRefDepth (DAv2 + token scalers, a tiny random config)."""
    from singref6d_jax.models import singref_depth as sd
    from singref6d_jax.train import singref_model
    from testing.configs import TINY_DAV2, TINY_SCALER

    mcfg = sd.SingRefDepthConfig(depth=TINY_DAV2, scaler=TINY_SCALER)
    spec = singref_model(mcfg, jax.random.PRNGKey(0), input_size=28)
    init = jax.tree.map(np.asarray, spec.params)
    ds = synthetic_depth_dataset("all", n_scenes=2, frames_per_scene=3, hw=(28, 42))
    cfg = TrainConfig.create(height=28, width=42, batch_size=2, epochs=1,
                             warmup_epochs=0.0, lr=5e-3)
    tr = make_trainer(spec.apply, None, None, cfg=cfg, steps_per_epoch=6)
    trainable, frozen = tr.partition(spec.params)
    assert set(trainable) == {"scaler"} and set(frozen) == {"depth"}
    frozen = tr.place_frozen(frozen)
    state = tr.init_state(trainable)
    losses = []
    batch = tr.shard_batch(load_batch(ds, [0, 5], (28, 42)), 2)
    for s in range(6):
        state, m = tr.train_step(state, frozen, batch)
        assert bool(m["finite"])
        losses.append(float(m["loss"]))
    assert tr.train_step._cache_size() == 1
    assert all(y < x for x, y in zip(losses, losses[1:])), losses   # same batch each step
    assert losses[-1] < 0.7 * losses[0], losses
    for x, y in zip(_leaves(frozen), _leaves({"depth": init["depth"]})):
        assert np.array_equal(x, y)
    n_scaler = sum(x.size for x in _leaves(init["scaler"]))
    assert 0 < n_scaler < sum(x.size for x in _leaves(init["depth"]))
    big = [x for x in _leaves(state["opt_state"]) if x.ndim > 0]
    assert sum(x.size for x in big) == 2 * n_scaler
    assert any(not np.array_equal(x, y) for x, y in
               zip(_leaves(state["params"]["scaler"]), _leaves(init["scaler"])))
