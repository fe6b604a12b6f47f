"""The fine-tuning loop, :func:`run`: orchestration only (datasets, model, trainer, resume,
steps, logs, checkpoints, evaluations, exports), each part living in its own module.

Process-wide JAX settings (the persistent compilation cache, ``jax.distributed``) are not
touched here; the entry point applies them (:func:`singref6d_jax.train.setup_process`).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Callable, Mapping

import jax
from jax.sharding import Mesh

from singref6d_jax.train.checkpoint import Checkpointer, check_resume
from singref6d_jax.train.config import TrainConfig, config_to_dict
from singref6d_jax.train.data import Prefetcher, build_datasets, train_batches
from singref6d_jax.train.evaluation import evaluate
from singref6d_jax.train.logging import MetricsLogger, StepLog, plot_loss_curve
from singref6d_jax.train.models import ModelSpec, build_model
from singref6d_jax.train.step import Trainer, make_trainer, to_host

__all__ = ["RunResult", "run"]

_RESUME_KEYS = ("batch_size", "seed", "epochs", "steps_per_epoch", "train_frames")


@dataclasses.dataclass(eq=False)
class RunResult:
    """What :func:`run` returns.

    Attributes:
      state: final train state (device arrays). frozen: the frozen params used.
      losses: ``[(step, loss or None)]`` for every step run in this call (``step`` = the
        1-based index of the step, ``None`` for a skipped non-finite step).
      eval: the last evaluation's metrics. summary: JSON-able summary (``summary.json``).
      trainer: the :class:`~singref6d_jax.train.step.Trainer`.
    """
    state: dict
    frozen: dict
    losses: list
    eval: dict
    summary: dict
    trainer: Trainer


def _write_json(path: Path, obj) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True))
    tmp.replace(path)


def _save(ckpt: Checkpointer, state: Mapping, meta_base: Mapping, cfg_dict: Mapping) -> int:
    """Checkpoint ``state`` at its own ``state["step"]``; returns that step."""
    step = int(to_host(state["step"]))
    meta = dict(meta_base, step=step, epoch=step // meta_base["steps_per_epoch"],
                nonfinite_skips=int(to_host(state["nonfinite_skips"])), config=cfg_dict,
                time=time.time())
    ckpt.save(step, state, meta)
    return step


def _donated(state: Mapping) -> bool:
    """Whether any buffer of ``state`` was donated to (consumed by) a step."""
    return any(isinstance(x, jax.Array) and x.is_deleted()
               for x in jax.tree_util.tree_leaves(state))


def _save_on_interrupt(ckpt: Checkpointer, state: Mapping, meta_base: Mapping,
                       cfg_dict: Mapping) -> int:
    """After a ``KeyboardInterrupt``: checkpoint the last completed state and return its
    step, or, if the interrupt hit a step after it consumed its donated input state, save
    nothing and raise ``KeyboardInterrupt`` saying which checkpoint a rerun resumes from."""
    if _donated(state):
        steps = ckpt.steps()
        ckpt.close()
        raise KeyboardInterrupt(
            "training interrupted inside a step whose input state was donated to it; that "
            "state no longer exists, so nothing was saved; a rerun resumes from "
            + (f"checkpoint step {steps[-1]} in {ckpt.directory}" if steps
               else f"scratch (no checkpoint in {ckpt.directory})"))
    return _save(ckpt, state, meta_base, cfg_dict)


def _eval_row(trainer, state, frozen, eval_ds, cfg: TrainConfig, pool, logger, step: int,
              spe: int) -> dict | None:
    if eval_ds is None or len(eval_ds) == 0:
        return None
    res = evaluate(trainer, state, frozen, eval_ds, batch_size=cfg.optim.batch_size,
                   hw=(cfg.data.height, cfg.data.width),
                   max_frames=cfg.runtime.eval_max_frames, pool=pool)
    logger.log("eval", {"step": int(step), "epoch": round(step / spe, 4), **res})
    return res


def _log_train(steplog: StepLog, logger: MetricsLogger, bar, state, step: int, t0: float,
               up_to: int | None = None) -> None:
    row = steplog.row(step, int(to_host(state["nonfinite_skips"])), up_to=up_to)
    if row is None:
        return
    row["time_s"] = round(time.time() - t0, 3)
    logger.log("train", row)
    if bar is not None:
        bar.set_postfix(loss=f"{row['loss']:.4f}" if row["loss"] is not None else "nan",
                        lr=f"{row['lr']:.2e}", skipped=row["nonfinite_skips"])


def run(cfg: TrainConfig, *, model: ModelSpec | None = None, train_ds=None, eval_ds=None,
        loss_fn: Callable | None = None, mesh: Mesh | None = None) -> RunResult:
    """Fine-tune per ``cfg`` (outputs and resume: :mod:`singref6d_jax.train`).

    Args:
      cfg: :class:`~singref6d_jax.train.config.TrainConfig`.
      model: a :class:`~singref6d_jax.train.models.ModelSpec` (default
        :func:`~singref6d_jax.train.models.build_model` ``(cfg)``).
      train_ds, eval_ds: datasets (``len`` and ``ds[i] -> dict`` with ``rgb`` uint8
        ``[H, W, 3]``, ``depth`` float32 ``[H, W]`` m, ``valid``, ``obj_mask`` bool
        ``[H, W]``, ``K`` ``[3, 3]``); default
        :func:`~singref6d_jax.train.data.build_datasets` ``(cfg)``. ``eval_ds=None`` with a
        given ``train_ds`` skips evaluation.
      loss_fn: default ``depth_loss_fn(cfg.loss)``. mesh: default all devices.

    A ``KeyboardInterrupt`` checkpoints the last completed step and is re-raised.
    """
    if not isinstance(cfg, TrainConfig):
        raise ValueError(f"cfg: got {type(cfg).__name__}, expected TrainConfig")
    rt, B = cfg.runtime, cfg.optim.batch_size
    if rt.compile_cache and jax.config.jax_compilation_cache_dir != rt.compile_cache:
        warnings.warn(f"runtime.compile_cache={rt.compile_cache!r} is not JAX's compilation "
                      "cache directory; it is a process-wide setting applied by the entry "
                      "point (singref6d_jax.train.setup_process), not by run()", RuntimeWarning)
    main_proc = jax.process_index() == 0
    out = Path(rt.out_dir)
    if main_proc:
        out.mkdir(parents=True, exist_ok=True)
    if train_ds is None:
        train_ds, eval_ds = build_datasets(cfg)
    n_train = len(train_ds)
    spe = n_train // B
    if spe < 1:
        raise ValueError(f"optim.batch_size: got {B}, expected <= the {n_train} training "
                         "frames (one full batch per step)")
    if B % jax.process_count():
        raise ValueError(f"optim.batch_size: got {B}, expected a multiple of the "
                         f"{jax.process_count()} processes")
    total = cfg.optim.epochs * spe
    end = min(total, rt.max_steps) if rt.max_steps else total

    model = build_model(cfg) if model is None else model
    trainer = make_trainer(model.apply, loss_fn, model.trainable, cfg=cfg,
                           steps_per_epoch=spe, mesh=mesh)
    trainable, frozen = trainer.partition(model.params)
    frozen = trainer.place_frozen(frozen)
    state = trainer.init_state(trainable, rt.seed)

    ckpt = Checkpointer(out / "checkpoints", rt.keep_last, rt.async_checkpoint)
    cfg_dict = config_to_dict(cfg)
    meta_base = {"batch_size": B, "seed": rt.seed, "epochs": cfg.optim.epochs,
                 "steps_per_epoch": spe, "train_frames": n_train, "model": model.name}
    start, resumed_from = 0, None
    if rt.resume:
        got = ckpt.restore_latest(trainer.abstract_state(state))
        if got is not None:
            rstate, rmeta, rstep = got
            check_resume(rmeta, meta_base, _RESUME_KEYS, rstep, ckpt.directory,
                         "--no-resume")
            state, start, resumed_from = rstate, int(rmeta["step"]), rstep
    elif ckpt.steps():
        raise ValueError(f"resume: got --no-resume but {ckpt.directory} already holds "
                         f"checkpoints {ckpt.steps()}; use a fresh out_dir or --resume")
    if main_proc:
        _write_json(out / "config.json", cfg_dict)
    logger = MetricsLogger(out, resume_step=start if resumed_from is not None else None,
                           enabled=main_proc)
    steplog = StepLog(spe)
    pool = concurrent.futures.ThreadPoolExecutor(max(1, cfg.data.num_workers))
    hw = (cfg.data.height, cfg.data.width)
    evaluate_at = functools.partial(_eval_row, trainer, frozen=frozen, eval_ds=eval_ds,
                                    cfg=cfg, pool=pool, logger=logger, spe=spe)
    last_eval: dict = {}
    t0 = time.time()
    t_first = None
    bar = None
    if rt.progress and main_proc:
        from tqdm.auto import tqdm

        bar = tqdm(total=end, initial=start, desc="train", dynamic_ncols=True,
                   file=sys.stderr)

    if rt.eval_at_start and resumed_from is None:
        last_eval = evaluate_at(state=state, step=0) or last_eval
    prefetch = None
    if start < end:
        prefetch = Prefetcher(functools.partial(
            train_batches, train_ds, trainer.shard_batch, start=start, end=end,
            steps_per_epoch=spe, batch_size=B, seed=rt.seed, hw=hw, pool=pool),
            cfg.data.prefetch)
    step_now = start
    try:
        for s, batch in (prefetch if prefetch is not None else ()):
            state, metrics = trainer.train_step(state, frozen, batch)
            step_now = s + 1
            steplog.add(step_now, metrics)
            if t_first is None:
                jax.block_until_ready(metrics["loss"])
                t_first = (time.time(), step_now)
            if bar is not None:
                bar.update(1)
            epoch_end = step_now % spe == 0
            if step_now % rt.log_every == 0 or epoch_end or step_now == end:
                _log_train(steplog, logger, bar, state, step_now, t0)
            if (rt.ckpt_every and step_now % rt.ckpt_every == 0) or \
                    (not rt.ckpt_every and epoch_end):
                _save(ckpt, state, meta_base, cfg_dict)
            if epoch_end and rt.eval_every and (step_now // spe) % rt.eval_every == 0 \
                    and step_now != end:
                last_eval = evaluate_at(state=state, step=step_now) or last_eval
    except KeyboardInterrupt:
        saved = _save_on_interrupt(ckpt, state, meta_base, cfg_dict)
        _log_train(steplog, logger, None, state, saved, t0, up_to=saved)
        ckpt.close()
        raise
    finally:
        if prefetch is not None:
            prefetch.close()
        if bar is not None:
            bar.close()
    _log_train(steplog, logger, bar, state, step_now, t0)
    _save(ckpt, state, meta_base, cfg_dict)
    ckpt.wait()
    last_eval = evaluate_at(state=state, step=step_now) or last_eval
    elapsed = time.time() - t0
    sps = None
    if t_first is not None and step_now > t_first[1]:
        sps = (step_now - t_first[1]) / max(time.time() - t_first[0], 1e-9)
    summary = {"step": int(step_now), "total_steps": total, "steps_per_epoch": spe,
               "train_frames": n_train, "eval_frames": len(eval_ds) if eval_ds else 0,
               "nonfinite_skips": int(to_host(state["nonfinite_skips"])),
               "updates": int(to_host(state["updates"])),
               "resumed_from": resumed_from, "num_devices": trainer.num_devices,
               "num_processes": jax.process_count(), "elapsed_s": round(elapsed, 3),
               "steps_per_s_after_first": sps, "eval": last_eval, "model": model.name,
               "restore_errors": [list(e) for e in ckpt.restore_errors]}
    for name, ds_ in (("train_ds", train_ds), ("eval_ds", eval_ds)):
        stats = getattr(ds_, "stats", None)
        if stats is not None:
            summary[f"{name}_stats"] = dict(stats)
    if main_proc:
        from singref6d_jax.checkpoint import save_npz

        save_npz(out / "scaler.npz", jax.tree.map(to_host, state["params"]),
                 dict(model.config, train_config=cfg_dict), kind="singref_scaler")
        plot_loss_curve(logger.rows, out / "loss_curve.png")
        _write_json(out / "summary.json", summary)
    ckpt.close()
    pool.shutdown(wait=False)
    return RunResult(state=state, frozen=frozen, losses=steplog.losses, eval=last_eval,
                     summary=summary, trainer=trainer)
