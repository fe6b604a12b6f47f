"""The PointDSC training loop: optimizer, jitted train / validation steps, :func:`run`.

Optimizer (:func:`make_optimizer`): PyTorch's ``Adam(lr, weight_decay=wd)`` is an L2 term,
``grad + wd * param``, fed to Adam's moments: ``optax.chain(optax.add_decayed_weights(wd),
optax.adam(lr))`` (eps 1e-8, betas 0.9 / 0.999, as torch), every parameter decayed (one
group, as the official ``model.parameters()``). The learning rate is injected
(``optax.inject_hyperparams``) and set at every step from ``optax.exponential_decay(lr,
steps_per_epoch, gamma, staircase=True)`` of the step (batches consumed), so it is
``lr * gamma ** epoch`` like the official ``ExponentialLR`` stepped once per epoch, skipped
steps included.

Train state (a plain dict, checkpointed whole with Orbax): ``step`` (batches consumed),
``updates`` (applied), ``params``, ``batch_stats``, ``opt_state``, ``rng`` (the
augmentation key: ``fold_in(rng, step)``), ``nonfinite_skips`` and ``acc`` (the running
sums of the epoch's metrics, so the epoch means survive a resume). A step whose loss or
gradients are not finite leaves params, BatchNorm statistics and optimizer state as they
were (the official trainer skips ``optimizer.step()``; its BatchNorm statistics, updated in
the forward pass, would take the bad batch in) and counts the skip.

Data order: epoch ``e`` visits the training samples in ``default_rng([seed, e])``
permutation order in full batches, so the batch of a step is a function of the step; with
the state that makes a resumed run repeat the uninterrupted one bit for bit (CPU).

Train metrics per step: the loss and its three parts (the transformation loss is computed
in model units, points times ``input_scale``, like the official's scene metres, even with
weight 0), inlier ``precision`` / ``recall`` / ``f1`` of ``logits > 0`` against the labels
recomputed from the augmented ground truth, the training forward's best-seed transform's
registration recall ``rr`` (release thresholds, :mod:`.config`) and ``rr_strict``, mean
rotation / translation errors, the inlier ratio, gradient norm and learning rate.
Validation (:func:`validate`) runs the test path :func:`singref6d_jax.models.pointdsc.apply`
on the un-augmented validation pairs: ``rr`` / ``rr_strict`` of the estimated transform
``T_raw`` (the official scores the estimate whether or not it would be accepted),
``accepted`` (the fraction with ``valid``), ``rr_accepted`` (registered and accepted),
``classification`` loss, inlier precision / recall / F1 of ``logits > 0`` and of the final
``labels``.

Outputs in ``out_dir``: ``config.json``, ``metrics.jsonl`` + ``train_log.csv`` (every
``log_every`` steps) + ``epoch_log.csv`` (epoch means) + ``eval_log.csv``
(:class:`~singref6d_jax.train.logging.MetricsLogger`), ``curves.json`` / ``curves.csv``
(one row per epoch: train means and that epoch's validation), ``checkpoints/<step>/``
(:class:`~singref6d_jax.train.checkpoint.Checkpointer`), ``pointdsc_best.npz`` + ``.json``
(the weights of the best validation ``rr``, :func:`singref6d_jax.models.pointdsc.save`;
``P.load`` reads them), ``pointdsc_final.npz`` + ``.json`` and ``summary.json``.
"""

from __future__ import annotations

import csv
import dataclasses
import time
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

import jax
import jax.numpy as jnp
import optax

from singref6d_jax.models import pointdsc as P
from singref6d_jax.train.checkpoint import Checkpointer, check_resume
from singref6d_jax.train.logging import MetricsLogger
from singref6d_jax.train.loop import _write_json   # the depth trainer's atomic JSON writer
from singref6d_jax.train.registration.config import RegistrationTrainConfig, config_to_dict
from singref6d_jax.train.registration.data import augment, dataset_id
from singref6d_jax.train.registration.losses import (classification_loss,
                                                     classification_metrics,
                                                     registration_metrics,
                                                     spectral_matching_loss,
                                                     transformation_loss)

__all__ = ["make_optimizer", "make_lr_schedule", "init_state", "make_train_step",
           "make_eval_step", "batch_indices", "validate", "RunResult", "run", "TRAIN_METRICS"]

_AUGMENT_STREAM = 0x70647363  # fold_in tag of the augmentation key ("pdsc")
TRAIN_METRICS = ("loss", "classification", "spectral", "transformation", "precision",
                 "recall", "f1", "inlier_ratio", "rr", "rr_strict", "re_mean", "te_mean")
_RESUME_KEYS = ("batch_size", "seed", "steps_per_epoch", "train_samples", "data_id")
_BATCH_KEYS = ("src", "dst", "valid", "T")


# ----------------------------------------------------------------------------- optimizer

def make_lr_schedule(cfg: RegistrationTrainConfig, steps_per_epoch: int) -> Callable:
    """``lr(step) = lr * gamma ** (step // steps_per_epoch)`` (``optax.exponential_decay``,
    staircase)."""
    if steps_per_epoch < 1:
        raise ValueError(f"steps_per_epoch: got {steps_per_epoch}, expected >= 1")
    return optax.exponential_decay(float(cfg.lr), int(steps_per_epoch), float(cfg.lr_gamma),
                                   staircase=True)


def make_optimizer(cfg: RegistrationTrainConfig) -> optax.GradientTransformation:
    """PyTorch ``Adam(lr, weight_decay)``: L2 decay added to the gradient, then Adam; the
    learning rate an injected hyperparameter (set per step by the train step)."""
    wd = float(cfg.weight_decay)

    def adam_l2(learning_rate):
        return optax.chain(optax.add_decayed_weights(wd), optax.adam(learning_rate))

    return optax.inject_hyperparams(adam_l2)(learning_rate=float(cfg.lr))


def _zeros_acc():
    return {"count": jnp.float32(0), **{k: jnp.float32(0) for k in TRAIN_METRICS}}


def init_state(cfg: RegistrationTrainConfig, variables: Mapping | None = None) -> dict:
    """A fresh train state; ``variables`` default :func:`~singref6d_jax.models.pointdsc.init`
    with ``PRNGKey(seed)``."""
    key = jax.random.PRNGKey(int(cfg.seed))
    if variables is None:
        variables = P.init(jax.random.fold_in(key, 1), cfg.model)
    params = jax.tree.map(lambda x: jnp.array(x, jnp.float32, copy=True),
                          dict(variables["params"]))
    stats = jax.tree.map(lambda x: jnp.array(x, jnp.float32, copy=True),
                         dict(variables["batch_stats"]))
    return {"step": jnp.int32(0), "updates": jnp.int32(0), "params": params,
            "batch_stats": stats, "opt_state": make_optimizer(cfg).init(params),
            "rng": jax.random.fold_in(key, _AUGMENT_STREAM), "nonfinite_skips": jnp.int32(0),
            "acc": _zeros_acc()}


# ----------------------------------------------------------------------------- steps

def _scaled_T(T, s):
    return T.at[..., :3, 3].multiply(np.float32(s))


def make_train_step(cfg: RegistrationTrainConfig, steps_per_epoch: int) -> Callable:
    """``train_step(state, batch) -> (state, metrics)`` (jitted; ``batch``: ``src, dst
    [B, N, 3]`` metres, ``valid [B, N]``, ``T [B, 4, 4]``)."""
    mc = cfg.model
    tx = make_optimizer(cfg)
    sched = make_lr_schedule(cfg, steps_per_epoch)
    spe = int(steps_per_epoch)
    s = float(mc.input_scale)

    def step_fn(state, batch):
        step = state["step"]
        b = augment(jax.random.fold_in(state["rng"], step), batch, cfg.augment)
        src, dst, valid, T = b["src"], b["dst"], b["valid"], b["T"]
        labels = P.inlier_labels(T, src, dst, valid, mc)
        epoch1 = step // spe + 1

        def loss_of(params):
            out, stats = P.forward_train({"params": params, "batch_stats": state["batch_stats"]},
                                         mc, src, dst, valid)
            cls = classification_loss(out["logits"], labels, valid, cfg.balanced)
            sm = spectral_matching_loss(out["M"], labels, valid, cfg.balanced)
            tr = transformation_loss(_scaled_T(out["final_trans"], s), src * s, dst * s,
                                     out["logits"], valid)
            loss = cfg.w_classification * cls + cfg.w_spectral * sm
            if cfg.w_transformation > 0:
                on = (epoch1 > cfg.transformation_start_epoch).astype(jnp.float32)
                loss = loss + on * cfg.w_transformation * tr
            return loss, (out, stats, {"classification": cls, "spectral": sm,
                                       "transformation": tr})

        (loss, (out, stats, parts)), grads = jax.value_and_grad(loss_of, has_aux=True)(
            state["params"])
        gnorm = optax.tree.norm(grads)
        finite = jnp.isfinite(loss) & jnp.isfinite(gnorm)
        lr = sched(step)
        opt_in = state["opt_state"]._replace(
            hyperparams={**state["opt_state"].hyperparams, "learning_rate": lr})
        updates, new_opt = tx.update(grads, opt_in, state["params"])
        new_params = optax.apply_updates(state["params"], updates)

        def keep(new, old):
            return jnp.where(finite, new, old)

        cm = classification_metrics(out["logits"], labels, valid)
        rm = registration_metrics(out["final_trans"], T, cfg.re_thre_deg, cfg.te_thre_m)
        rs = registration_metrics(out["final_trans"], T, cfg.strict_re_deg, cfg.strict_te_m)
        metrics = {"loss": loss, **parts, **cm, "rr": rm["rr"], "rr_strict": rs["rr"],
                   "re_mean": rm["re_mean"], "te_mean": rm["te_mean"]}
        acc = jax.tree.map(lambda a: jnp.where(step % spe == 0, 0.0, a), state["acc"])
        acc = {"count": acc["count"] + finite.astype(jnp.float32),
               **{k: acc[k] + jnp.where(finite, metrics[k].astype(jnp.float32), 0.0)
                  for k in TRAIN_METRICS}}
        new_state = {
            "step": step + 1,
            "updates": state["updates"] + finite.astype(jnp.int32),
            "params": jax.tree.map(keep, new_params, state["params"]),
            "batch_stats": jax.tree.map(keep, dict(stats), state["batch_stats"]),
            "opt_state": jax.tree.map(keep, new_opt, state["opt_state"]),
            "rng": state["rng"],
            "nonfinite_skips": state["nonfinite_skips"] + (~finite).astype(jnp.int32),
            "acc": acc,
        }
        return new_state, {**metrics, "grad_norm": gnorm, "finite": finite, "lr": lr}

    return jax.jit(step_fn)


def make_eval_step(cfg: RegistrationTrainConfig) -> Callable:
    """``eval_step(variables, batch) -> per-pair arrays`` (jitted; the test path
    :func:`~singref6d_jax.models.pointdsc.apply`; ``batch`` adds ``labels [B, N]``)."""
    mc = cfg.model

    def ev(variables, batch):
        src, dst, valid, T = batch["src"], batch["dst"], batch["valid"], batch["T"]
        out = P.apply(variables, mc, src, dst, valid)
        labels = P.inlier_labels(T, src, dst, valid, mc)
        rm = registration_metrics(out["T_raw"], T, cfg.re_thre_deg, cfg.te_thre_m)
        rs = registration_metrics(out["T_raw"], T, cfg.strict_re_deg, cfg.strict_te_m)
        y, lg = labels & valid, out["logits"]
        p_logit, p_final = (lg > 0) & valid, out["labels"] & valid
        bce = jax.vmap(lambda a, b, c: classification_loss(a[None], b[None], c[None],
                                                           cfg.balanced))(lg, y, valid)
        return {"ok": rm["ok"], "ok_strict": rs["ok"], "re": rm["re"], "te": rm["te"],
                "accepted": out["valid"], "classification": bce,
                "n_valid": jnp.sum(valid, -1), "n_pos": jnp.sum(y, -1),
                "tp_logit": jnp.sum(p_logit & y, -1), "pred_logit": jnp.sum(p_logit, -1),
                "tp_final": jnp.sum(p_final & y, -1), "pred_final": jnp.sum(p_final, -1)}

    return jax.jit(ev)


def _prf(tp, pred, pos):
    p = tp / pred if pred else 0.0
    r = tp / pos if pos else 0.0
    return p, r, (2 * p * r / (p + r) if p + r else 0.0)


def validate(eval_step: Callable, variables: Mapping, data: Mapping, batch_size: int) -> dict:
    """Validation metrics of ``variables`` over the split ``data`` (module docstring); the
    last batch is padded with copies of its last pair, which are not counted."""
    n = len(data["src"])
    rows = []
    for i in range(0, n, batch_size):
        idx = np.arange(i, min(i + batch_size, n))
        pad = np.concatenate([idx, np.full(batch_size - len(idx), idx[-1])])
        out = jax.device_get(eval_step(variables, {k: data[k][pad] for k in _BATCH_KEYS}))
        rows.append({k: np.asarray(v)[:len(idx)] for k, v in out.items()})
    r = {k: np.concatenate([x[k] for x in rows]) for k in rows[0]}
    tot = {k: float(r[k].sum()) for k in ("tp_logit", "pred_logit", "tp_final", "pred_final",
                                           "n_pos", "n_valid")}
    pl, rl, fl = _prf(tot["tp_logit"], tot["pred_logit"], tot["n_pos"])
    pf, rf, ff = _prf(tot["tp_final"], tot["pred_final"], tot["n_pos"])
    w = r["n_valid"].astype(np.float64)
    fin_re = np.where(np.isfinite(r["re"]), r["re"], 180.0)
    return {"pairs": int(n), "rr": float(r["ok"].mean()), "rr_strict": float(r["ok_strict"].mean()),
            "accepted": float(r["accepted"].mean()),
            "rr_accepted": float((r["ok"] & r["accepted"]).mean()),
            "re_median": float(np.median(fin_re)),
            "te_median": float(np.median(np.where(np.isfinite(r["te"]), r["te"], 1.0))),
            "classification": float((r["classification"] * w).sum() / max(w.sum(), 1.0)),
            "precision": pl, "recall": rl, "f1": fl,
            "precision_final": pf, "recall_final": rf, "f1_final": ff,
            "inlier_ratio": tot["n_pos"] / max(tot["n_valid"], 1.0)}


# ----------------------------------------------------------------------------- data order

class _Order:
    """Epoch permutations ``default_rng([seed, epoch])`` (cached per epoch)."""

    def __init__(self, n: int, batch_size: int, seed: int):
        self.n, self.B, self.seed = int(n), int(batch_size), int(seed)
        self.spe = self.n // self.B
        self._epoch, self._perm = None, None

    def __call__(self, step: int) -> np.ndarray:
        e, j = divmod(int(step), self.spe)
        if e != self._epoch:
            self._epoch, self._perm = e, np.random.default_rng([self.seed, e]).permutation(self.n)
        return self._perm[j * self.B:(j + 1) * self.B]


def batch_indices(step: int, n: int, batch_size: int, seed: int) -> np.ndarray:
    """The sample indices of ``step``'s batch (module docstring)."""
    return _Order(n, batch_size, seed)(step)


# ----------------------------------------------------------------------------- run

@dataclasses.dataclass(eq=False)
class RunResult:
    """What :func:`run` returns: the final ``state``, per-step ``losses`` ``[(step, loss or
    None)]`` of this call, the per-epoch ``curves`` rows, the last ``eval`` and the
    ``summary`` (``summary.json``)."""
    state: dict
    losses: list
    curves: list
    eval: dict
    summary: dict


def _write_curves(out: Path, curves: list) -> None:
    _write_json(out / "curves.json", curves)
    if not curves:
        return
    cols = []
    for r in curves:
        cols += [k for k in r if k not in cols]
    with open(out / "curves.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols)
        w.writeheader()
        w.writerows(curves)


def _variables(state) -> dict:
    return {"params": state["params"], "batch_stats": state["batch_stats"]}


def _host(x):
    return jax.tree.map(lambda a: np.asarray(a), jax.device_get(x))


def _mean_row(rows: list) -> dict:
    ok = [m for m in rows if bool(m["finite"])]
    row = {k: (float(np.mean([float(m[k]) for m in ok])) if ok else None)
           for k in TRAIN_METRICS}
    last = rows[-1]
    row.update(lr=float(last["lr"]), grad_norm=float(last["grad_norm"]),
               steps_in_row=len(rows), finite_steps_in_row=len(ok))
    return row


def run(cfg: RegistrationTrainConfig, data: Mapping, *, variables: Mapping | None = None
        ) -> RunResult:
    """Train per ``cfg`` on ``data`` (:func:`~singref6d_jax.train.registration.data.
    load_dataset`'s dict: ``"train"``, optional ``"val"``, ``"meta"``); outputs and resume
    as the module docstring. ``variables``: initial weights (default ``P.init``)."""
    if not isinstance(cfg, RegistrationTrainConfig):
        raise ValueError(f"cfg: got {type(cfg).__name__}, expected RegistrationTrainConfig")
    train, val = data["train"], data.get("val")
    B = cfg.batch_size
    n_train = len(train["src"])
    spe = n_train // B
    if spe < 1:
        raise ValueError(f"batch_size: got {B}, expected <= the {n_train} training samples")
    total = cfg.epochs * spe
    end = min(total, cfg.max_steps) if cfg.max_steps else total
    out = Path(cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg_dict = config_to_dict(cfg)
    meta_base = {"batch_size": B, "seed": int(cfg.seed), "steps_per_epoch": spe,
                 "train_samples": n_train, "data_id": dataset_id(data)}

    state = init_state(cfg, variables)
    ckpt = Checkpointer(out / "checkpoints", cfg.keep_last)
    start, resumed_from = 0, None
    best = {"rr": -1.0, "step": None}
    curves: list = []
    if cfg.resume:
        abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), state)
        got = ckpt.restore_latest(abstract)
        if got is not None:
            rstate, rmeta, rstep = got
            check_resume(rmeta, meta_base, _RESUME_KEYS, rstep, ckpt.directory,
                         "resume=False")
            state, start, resumed_from = rstate, int(rmeta["step"]), rstep
            best = dict(rmeta.get("best", best))
            curves = [r for r in rmeta.get("curves", []) if r["step"] <= start]
    elif ckpt.steps():
        raise ValueError(f"resume: got resume=False but {ckpt.directory} already holds "
                         f"checkpoints {ckpt.steps()}; use a fresh out_dir or resume=True")
    _write_json(out / "config.json", cfg_dict)
    logger = MetricsLogger(out, resume_step=start if resumed_from is not None else None)

    train_step = make_train_step(cfg, spe)
    eval_step = make_eval_step(cfg) if val is not None else None
    order = _Order(n_train, B, cfg.seed)
    t0 = time.time()
    last_eval: dict = {}
    losses: list = []

    def do_eval(step: int) -> dict:
        nonlocal best
        if eval_step is None:
            return {}
        t = time.time()
        res = validate(eval_step, _variables(state), val, B)
        res["eval_s"] = round(time.time() - t, 3)
        logger.log("eval", {"step": int(step), "epoch": round(step / spe, 4), **res})
        if res["rr"] > best["rr"]:
            best = {"rr": res["rr"], "step": int(step), "epoch": round(step / spe, 4),
                    "rr_strict": res["rr_strict"]}
            _export(out / "pointdsc_best", state, cfg, meta_base, data, best)
        return res

    def save(step: int) -> None:
        meta = dict(meta_base, step=int(step), epoch=step // spe, best=best, curves=curves,
                    nonfinite_skips=int(state["nonfinite_skips"]), config=cfg_dict,
                    time=time.time())
        ckpt.save(int(step), state, meta)

    bar = None
    if cfg.progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=end, initial=start, desc="train pointdsc", dynamic_ncols=True)
    if cfg.eval_at_start and resumed_from is None and start < end:
        last_eval = do_eval(0)
    pending: list = []
    step = start
    try:
        while step < end:
            idx = order(step)
            batch = {k: train[k][idx] for k in _BATCH_KEYS}
            state, metrics = train_step(state, batch)
            step += 1
            pending.append(metrics)
            if bar is not None:
                bar.update(1)
            epoch_end = step % spe == 0
            if step % cfg.log_every == 0 or epoch_end or step == end:
                host = jax.device_get(pending)
                for j, m in enumerate(host):
                    s_ = step - len(host) + j + 1
                    losses.append((s_, float(m["loss"]) if bool(m["finite"]) else None))
                row = _mean_row(host)
                row.update(step=step, epoch=round(step / spe, 4),
                           nonfinite_skips=int(state["nonfinite_skips"]),
                           time_s=round(time.time() - t0, 3))
                logger.log("train", row)
                if bar is not None and row["loss"] is not None:
                    bar.set_postfix(loss=f"{row['loss']:.4f}", f1=f"{row['f1']:.3f}")
                pending = []
            if epoch_end or step == end:
                acc = _host(state["acc"])
                cnt = float(acc["count"])
                erow = {"epoch": round(step / spe, 4), "step": step,
                        "lr": float(make_lr_schedule(cfg, spe)(step - 1)),
                        **{f"train_{k}": (float(acc[k]) / cnt if cnt else None)
                           for k in TRAIN_METRICS},
                        "nonfinite_skips": int(state["nonfinite_skips"])}
                logger.log("epoch", erow)
                if val is not None and (step == end or (
                        cfg.eval_every and epoch_end and (step // spe) % cfg.eval_every == 0)):
                    last_eval = do_eval(step)
                    erow.update({f"val_{k}": v for k, v in last_eval.items()
                                 if k not in ("pairs", "eval_s")})
                erow["time_s"] = round(time.time() - t0, 3)
                curves.append(erow)
                _write_curves(out, curves)
            if (cfg.ckpt_every and step % cfg.ckpt_every == 0) or \
                    (not cfg.ckpt_every and epoch_end) or step == end:
                save(step)
    except KeyboardInterrupt:
        save(step)
        ckpt.close()
        raise
    finally:
        if bar is not None:
            bar.close()
    ckpt.wait()
    elapsed = time.time() - t0
    _export(out / "pointdsc_final", state, cfg, meta_base, data, {"step": int(step)})
    summary = {"step": int(step), "total_steps": total, "steps_per_epoch": spe,
               "train_samples": n_train, "val_samples": 0 if val is None else len(val["src"]),
               "updates": int(state["updates"]),
               "nonfinite_skips": int(state["nonfinite_skips"]),
               "resumed_from": resumed_from, "elapsed_s": round(elapsed, 3), "best": best,
               "eval": last_eval, "data_id": meta_base["data_id"],
               "data_meta": data.get("meta", {}),
               "restore_errors": [list(e) for e in ckpt.restore_errors]}
    _write_json(out / "summary.json", summary)
    _write_curves(out, curves)
    ckpt.close()
    return RunResult(state=state, losses=losses, curves=curves, eval=last_eval, summary=summary)


def _export(path: Path, state, cfg: RegistrationTrainConfig, meta_base: Mapping, data: Mapping,
            info: Mapping) -> None:
    dmeta = data.get("meta", {})
    extra = {"trained": {"data_id": meta_base["data_id"], "data_seeds": dmeta.get("seeds"),
                         "data_config": dmeta.get("config"), "batch_size": cfg.batch_size,
                         "lr": cfg.lr, "weight_decay": cfg.weight_decay,
                         "lr_gamma": cfg.lr_gamma, "balanced": cfg.balanced,
                         "augment": cfg.augment.to_dict(), **dict(info)}}
    P.save(path, _host(_variables(state)), cfg.model, extra=extra)
