"""The evaluation loop: :func:`make_batches` (static-shape batches for ``infer``),
:func:`evaluate_pairs` (``infer`` over every pair -> records and counts) and :func:`run`
(one depth/matcher setting on one dataset, every output written; orchestration only: the
pairs come from :mod:`.pairs`, the records from :mod:`.records`, the files from :mod:`.io`
and the tables and figures from :mod:`.report`).
"""

from __future__ import annotations

import os
import time
from typing import Callable, Iterable, Iterator, Mapping, Sequence

import numpy as np

from singref6d_jax.evaluate.io import (bop_csv_filename, bop_method_name, image_times,
                                       jsonable, result_identity, write_bop_csv, write_json,
                                       write_per_pair, write_text)
from singref6d_jax.evaluate.pairs import (PRESETS, EvalSample, SyntheticPairs, _check_n,
                                          open_pairs)
from singref6d_jax.evaluate.records import (FAILURE_STATUSES, pair_record, summarize_records,
                                            summarize_records_by)
from singref6d_jax.evaluate.report import (binned_table, object_names, plot_recall_curves,
                                           plot_viewpoint_gap, summary_markdown,
                                           sweep_markdown, viewpoint_gap_table)

__all__ = ["make_batches", "evaluate_pairs", "run", "SWEEP_PRESETS", "WEIGHT_KEYS"]

# presets that sweep evaluation conditions (the pair presets are :data:`.pairs.PRESETS`)
SWEEP_PRESETS = ("depth-noise",)

# the weights a setting may be given (run's ``weights``, recorded in the summary's setting)
WEIGHT_KEYS = ("depth", "scaler", "loftr", "pointdsc")


_BATCH_KEYS = ("query_rgb", "ref_rgb", "query_mask", "ref_mask", "K_query", "K_ref",
               "T_ref", "query_depth", "ref_depth")


def _stack(samples: Sequence[EvalSample], batch_size: int) -> dict:
    pad = list(samples) + [samples[-1]] * (batch_size - len(samples))
    return {k: np.stack([getattr(s, k) for s in pad]) for k in _BATCH_KEYS}


def make_batches(samples: Iterable[EvalSample], batch_size: int
                 ) -> Iterator[tuple[list, dict]]:
    """Group consecutive samples with equal image sizes into batches for ``infer``.

    Yields ``(samples, batch)``: ``batch`` always holds ``batch_size`` pairs (a short
    last group is padded by repeating its last sample, so ``infer`` sees one static shape);
    only the first ``len(samples)`` outputs are real.
    """
    bs = _check_n(batch_size, "batch_size")
    cur: list = []
    shape = None
    for s in samples:
        sh = (s.query_rgb.shape, s.ref_rgb.shape)
        if cur and (sh != shape or len(cur) == bs):
            yield cur, _stack(cur, bs)
            cur = []
        shape = sh
        cur.append(s)
    if cur:
        yield cur, _stack(cur, bs)


def _corrupt(samples, batch: dict, noise, seed: int) -> list:
    """Replace the batch's depths by ``noise``'s corruption of each sample's (padding copies
    the last real pair); the samples keep the dataset's depth (the VSD test depth). Returns
    each real sample's ``(factor_query, factor_ref)``."""
    from singref6d_jax.data.depth_noise import corrupt_pair

    factors = []
    for i, s in enumerate(samples):
        qd, rd, fq, fr = corrupt_pair(noise, s.query_depth, s.ref_depth, seed=seed,
                                      pair=s.index)
        batch["query_depth"][i], batch["ref_depth"][i] = qd, rd
        factors.append((fq, fr))
    n = len(samples)
    batch["query_depth"][n:] = batch["query_depth"][n - 1]
    batch["ref_depth"][n:] = batch["ref_depth"][n - 1]
    return factors


def evaluate_pairs(pairs, config, params=None, *, batch_size: int = 4, seed: int = 0,
                   progress: bool = True, desc: str = "evaluate",
                   infer_fn: Callable | None = None, depth_noise=None, mesh=None
                   ) -> tuple[list[dict], dict]:
    """Run ``infer`` over every pair and compute its errors.

    Args:
      pairs: :class:`~.pairs.SyntheticPairs` / :class:`~.pairs.DatasetPairs` (iterable of
        :class:`~.pairs.EvalSample` with ``eval_model(obj_id)`` and ``len``).
      config: :class:`~singref6d_jax.pipeline.PipelineConfig`. params: param tree (``None``
        for oracle depth + SIFT).
      batch_size: pairs per ``infer`` call. seed: RANSAC key = ``fold_in(PRNGKey(seed), b)``
        for batch ``b``.
      progress: tqdm progress bar. infer_fn: replaces :func:`~singref6d_jax.pipeline.infer`
        (same signature), e.g. to wrap it.
      depth_noise: ``None`` or a :class:`~singref6d_jax.data.depth_noise.DepthNoise` (or
        its spec text): the depth ``infer`` sees is the dataset's corrupted by it (seeded
        by ``seed`` and the pair index: the same errors whatever the batch size), while the
        ground truth and the VSD test depth stay the dataset's; each record then holds its
        ``ceiling`` (:func:`~.records.ceiling_pose`). Exact depth (all terms 0) is ``None``.
      mesh: ``None`` (JAX's default device) or a ``"data"`` mesh of ``n`` devices
        (:func:`singref6d_jax.sharding.make_mesh`): each call runs ``n`` of the one-device
        run's batches, one per device (``batch_size`` pairs each, with the keys the
        one-device run gives them; the parameters replicated once), every process of a
        multi-process run holding the rows of its devices, and the outputs gathered back to
        every process. The records are those of the one-device run, in the same order.
    Returns:
      ``(records, counts)``: one dict per attempted pair (identity, reference, geodesic,
      bin, valid, ``status`` (a :data:`~singref6d_jax.status.STATUS_NAMES` name),
      ``confidence`` (= ``score``, 0 when not valid), timing, ``T_est``/``T_gt``, every
      :func:`~singref6d_jax.metrics.pose.pose_errors` field, ``re_sym`` (rotation error to
      the closest symmetric equivalent, radians) and ``false_valid`` (valid but ``re_sym``
      above :data:`~.records.FALSE_VALID_DEG`)) in pair order, and ``counts = {attempted, valid,
      failed, false_valid, failures_by_status {status name: pairs}, batches,
      warmup_calls}`` (the failures by status add up to ``failed``). The first batch of
      each new image shape is run once untimed (jit compilation) before the timed call, so
      ``time_s`` (batch wall time / real pairs in it) is steady-state; the BOP CSV's
      per-image time is the sum of ``time_s`` over the image's pairs (:func:`~.io.image_times`).
    """
    import jax
    from tqdm.auto import tqdm

    from singref6d_jax.pipeline import PipelineConfig, infer

    if not isinstance(config, PipelineConfig):
        raise ValueError(f"config: got {type(config).__name__}, expected a PipelineConfig")
    infer_fn = infer if infer_fn is None else infer_fn
    if depth_noise is not None:
        from singref6d_jax.data.depth_noise import parse_depth_noise

        depth_noise = parse_depth_noise(depth_noise)
        depth_noise = None if depth_noise.exact else depth_noise
    n_dev = 1
    if mesh is not None:
        from singref6d_jax import sharding as shd

        n_dev = mesh.devices.size
        params = None if params is None else shd.replicate(params, mesh)
    root_key = jax.random.PRNGKey(int(seed))
    records: list[dict] = []
    counts = {"attempted": 0, "valid": 0, "failed": 0, "false_valid": 0,
              "failures_by_status": {n: 0 for n in FAILURE_STATUSES}, "batches": 0,
              "warmup_calls": 0}
    seen_shapes = set()
    bar = tqdm(total=len(pairs), desc=desc, unit="pair",
               disable=not progress or (mesh is not None and jax.process_index() != 0))
    try:
        for group in _device_groups(make_batches(pairs, batch_size), n_dev):
            parts = []
            for b, samples, batch in group:
                batch["key"] = jax.random.fold_in(root_key, b)
                factors = (_corrupt(samples, batch, depth_noise, seed)
                           if depth_noise is not None else [None] * len(samples))
                parts.append((samples, batch, factors))
            batch = parts[0][1]
            shp = (batch["query_rgb"].shape, batch["ref_rgb"].shape)
            if mesh is not None:
                batch = shd.shard_batch(_device_batch([p[1] for p in parts], n_dev), mesh)
            if shp not in seen_shapes:
                jax.block_until_ready(infer_fn(params, batch, config)["T_query"])
                seen_shapes.add(shp)
                counts["warmup_calls"] += 1
            t0 = time.perf_counter()
            out = infer_fn(params, batch, config)
            jax.block_until_ready(out["T_query"])
            if mesh is not None:
                out = shd.gather(out)
            n_real = sum(len(p[0]) for p in parts)
            dt = (time.perf_counter() - t0) / n_real
            for j, (samples, _, factors) in enumerate(parts):
                counts["batches"] += 1
                for i, s in enumerate(samples):
                    rec = pair_record(s, out, j * batch_size + i, pairs.eval_model(s.obj_id),
                                      dt, factors[i])
                    records.append(rec)
                    counts["attempted"] += 1
                    counts["valid" if rec["valid"] else "failed"] += 1
                    counts["false_valid"] += rec["false_valid"]
                    if not rec["valid"]:
                        counts["failures_by_status"][rec["status"]] += 1
            bar.update(n_real)
            bar.set_postfix(valid=counts["valid"], failed=counts["failed"])
    finally:
        bar.close()
    return records, counts


def _device_groups(batches, n: int):
    """The one-device batches (:func:`make_batches`), numbered, in groups of up to ``n``
    consecutive batches of one image shape: one group per call on an ``n``-device mesh."""
    group, shape = [], None
    for b, (samples, batch) in enumerate(batches):
        sh = (batch["query_rgb"].shape, batch["ref_rgb"].shape)
        if group and (sh != shape or len(group) == n):
            yield group
            group = []
        shape = sh
        group.append((b, samples, batch))
    if group:
        yield group


def _device_batch(batches: list, n: int) -> dict:
    """One batch of ``n`` one-device batches (a short group padded with copies of its last),
    device ``j`` holding batch ``j`` with the per-pair keys the one-device call gives its
    pairs (``split(key, batch_size)``): every pair's result is that of the one-device run."""
    import jax

    batches = batches + [batches[-1]] * (n - len(batches))
    out = {k: np.concatenate([b[k] for b in batches]) for k in batches[0]
           if k != "key" and batches[0][k] is not None}
    out["pair_keys"] = np.concatenate([np.asarray(jax.random.split(
        b["key"], len(b["query_rgb"]))) for b in batches])
    return out


def _compute_dtypes(config) -> dict:
    """The compute dtypes the learned parts of ``config`` run in (``{}`` without any)."""
    out = {}
    if config.depth_model is not None and config.depth == "learned":
        out["depth"] = config.depth_model.depth.dtype
    if config.loftr is not None and config.matcher == "loftr":
        out["matcher"] = config.loftr.compute_dtype
    return out


def _setting(config, weights: Mapping | None) -> dict:
    """The summary's ``setting``: what was evaluated -- matcher, depth, depth prior, crop
    size, dense verification (bool), the compute dtypes (:func:`_compute_dtypes`), the
    registration (``config.registration``: ``"ransac"`` or ``"pointdsc"``) and, when
    ``weights`` is given, ``weights``: ``{"depth", "scaler", "loftr", "pointdsc"}``, each the
    spec as given (``str``) or ``None``. ``ValueError`` for a ``weights`` that is not such a
    mapping, or that names weights for a part the setting does not run (LoFTR weights with
    SIFT, PointDSC weights with RANSAC, ...): a record of weights that did not run."""
    setting = {"matcher": config.matcher, "depth": config.depth,
               "depth_prior": config.depth_prior, "crop_size": config.crop_size,
               "verify": config.verify is not None, "precision": _compute_dtypes(config),
               "registration": config.registration,
               "sift_affine_tilt": config.sift.affine_tilt if config.matcher == "sift" else None}
    if weights is None:
        return setting
    if not isinstance(weights, Mapping):
        raise ValueError(f"weights: got a {type(weights).__name__}, expected a mapping of "
                         f"some of {WEIGHT_KEYS} to the weights given (or None)")
    unknown = [k for k in weights if k not in WEIGHT_KEYS]
    if unknown:
        raise ValueError(f"weights: got the keys {unknown}, expected some of {WEIGHT_KEYS}")
    runs = {"depth": ("depth", "learned"), "scaler": ("depth", "learned"),
            "loftr": ("matcher", "loftr"), "pointdsc": ("registration", "pointdsc")}
    for k, v in weights.items():
        field, needed = runs[k]
        if v is not None and getattr(config, field) != needed:
            raise ValueError(f"weights: got {k}={str(v)!r} with config.{field}="
                             f"{getattr(config, field)!r}, expected {k}=None (or "
                             f"config.{field}={needed!r}, which runs them)")
    setting["weights"] = {k: None if weights.get(k) is None else str(weights[k])
                          for k in WEIGHT_KEYS}
    return setting


def _gap_frame(pairs) -> str:
    """The rotation frame of a viewpoint-gap pair set: ``"world"``, ``"camera"`` or
    ``"mixed"`` (from the specs evaluated, so a reloaded pair list is described right)."""
    frames = {s.frame for s in pairs.specs} if isinstance(pairs, SyntheticPairs) else {"world"}
    return frames.pop() if len(frames) == 1 else "mixed"


def run(dataset: str = "synthetic", *, root: str | None = None, out: str = "outputs/eval",
        n_pairs: int = 40, seed: int = 0, config=None, params=None,
        preset: str | None = None, pair_list: str | None = None, batch_size: int = 4,
        hw: tuple[int, int] = (480, 640), angles: Sequence[float] | None = None,
        gap_frame: str = "world", min_visib_fract: float = 0.0,
        loader_kwargs: Mapping | None = None, progress: bool = True,
        verbose: bool = True, infer_fn: Callable | None = None, depth_noise=None,
        devices=None, weights: Mapping | None = None) -> dict:
    """Evaluate one depth/matcher/registration setting on a dataset and write every output
    (see :mod:`singref6d_jax.evaluate`). ``config=None`` means oracle depth + SIFT +
    RANSAC. ``weights``: ``None`` or what to record of the weights the setting was loaded
    from, ``{"depth", "scaler", "loftr", "pointdsc"}`` (some or all; each the spec as
    given, e.g. a registry name or a path, or ``None`` where unused), checked against
    ``config`` before anything runs. The summary's ``setting`` records the matcher, depth,
    verification, precision and registration (``config.registration``) and, when given,
    the weights (:func:`_setting`); ``summary.md`` names the registration under its title
    (:func:`~.report.registration_line`). The pair
    arguments are :func:`~singref6d_jax.evaluate.pairs.open_pairs`'s; ``batch_size``,
    ``seed``, ``infer_fn`` (replaces :func:`~singref6d_jax.pipeline.infer`) and
    ``depth_noise`` (the depth-error model applied to the depth ``infer`` sees) are
    :func:`evaluate_pairs`'s. ``devices``: ``None`` (JAX's default device), a number or
    ``"all"``: each device of a ``"data"`` mesh of that many devices (of every process after
    ``jax.distributed.initialize``) runs one of the one-device run's batches per call
    (:func:`evaluate_pairs`); in a multi-process
    run every process evaluates and process 0 alone writes the files. ``preset``: ``None``, a preset name or a sequence of them:
    the pair preset ``"viewpoint-gap"`` and/or ``"depth-noise"``, which runs the evaluation
    once per condition of
    :data:`~singref6d_jax.data.depth_noise.DEPTH_NOISE_CONDITIONS` (exact, mild, typical,
    poor) into ``out/CONDITION/`` and writes ``out/sweep.md`` / ``out/sweep.json``.
    ``verbose`` prints ``summary.md``. Returns the summary document written to
    ``summary.json`` (with ``files``: the paths written; for the sweep, the sweep document
    with the (shared) ``setting`` and each condition's summary under ``conditions``)."""
    from singref6d_jax.data.depth_noise import parse_depth_noise
    from singref6d_jax.pipeline import PipelineConfig

    if config is None:
        config = PipelineConfig(depth="oracle", matcher="sift")
    if not isinstance(config, PipelineConfig):
        raise ValueError(f"config: got {type(config).__name__}, expected a PipelineConfig")
    setting = _setting(config, weights)       # a contradicting weights record fails here
    presets = (() if preset is None else (preset,) if isinstance(preset, str)
               else tuple(dict.fromkeys(preset)))
    for p in presets:
        if p not in PRESETS + SWEEP_PRESETS:
            raise ValueError(f"preset: got {p!r}, expected one of {PRESETS + SWEEP_PRESETS}")
    pair_presets = [p for p in presets if p in PRESETS]
    if len(pair_presets) > 1:
        raise ValueError(f"preset: got the pair presets {pair_presets}, expected at most one")
    preset = pair_presets[0] if pair_presets else None
    kw = dict(root=root, n_pairs=n_pairs, seed=seed, config=config, params=params,
              preset=preset, pair_list=pair_list, batch_size=batch_size, hw=hw, angles=angles,
              gap_frame=gap_frame, min_visib_fract=min_visib_fract,
              loader_kwargs=loader_kwargs, progress=progress, verbose=verbose,
              infer_fn=infer_fn, devices=devices, weights=weights)
    if "depth-noise" in presets:
        if depth_noise is not None:
            raise ValueError(f"depth_noise: got {depth_noise!r} with preset 'depth-noise', "
                             "expected None (the preset sweeps the conditions itself)")
        return _sweep(dataset, out, kw)
    noise = parse_depth_noise(depth_noise)
    mesh = None
    if devices is not None:
        from singref6d_jax.sharding import make_mesh, parse_devices

        mesh = make_mesh(parse_devices(devices))
    writer = mesh is None or _process_index() == 0
    pairs = open_pairs(dataset, root=root, n_pairs=n_pairs, seed=seed, pair_list=pair_list,
                       hw=hw, preset=preset, angles=angles, gap_frame=gap_frame,
                       min_visib_fract=min_visib_fract, loader_kwargs=loader_kwargs)
    # the BOP file name first, so a dataset it cannot name fails before any inference
    ident = result_identity(pairs, dataset)
    try:
        csv_name = bop_csv_filename(bop_method_name(config), *ident)
    except ValueError as e:
        raise ValueError(f"BOP results file name for {dataset} {root!r}: {e} (a BOP "
                         "dataset's folder name is its bop_toolkit name; give another one "
                         "with loader_kwargs dataset_name= / --dataset-name)") from None
    files = {"pairs": os.path.join(out, "pairs.json")}
    if writer:
        os.makedirs(out, exist_ok=True)
        pairs.save(files["pairs"])
    t0 = time.perf_counter()
    records, counts = evaluate_pairs(pairs, config, params, batch_size=batch_size, seed=seed,
                                     progress=progress, infer_fn=infer_fn,
                                     desc=f"{dataset} {config.matcher}/{config.depth}",
                                     depth_noise=None if noise.exact else noise, mesh=mesh)
    wall = time.perf_counter() - t0
    counts["not_evaluated"] = len(pairs) - counts["attempted"]
    overall = summarize_records(records)
    by_bin, _ = binned_table(records)
    by_obj = summarize_records_by(records, [r["obj_id"] for r in records]) if records else {}
    names = object_names(pairs, by_obj)
    files["bop_csv"] = os.path.join(out, csv_name)
    files["per_pair_csv"] = os.path.join(out, "per_pair.csv")
    files["per_pair_jsonl"] = os.path.join(out, "per_pair.jsonl")
    files["recall_plot"] = os.path.join(out, "recall_curves.png")
    n_csv = sum(bool(r["valid"]) for r in records)
    if writer:
        n_csv = write_bop_csv(files["bop_csv"], records)
        write_per_pair(out, records)
        plot_recall_curves(
            records, files["recall_plot"],
            f"{dataset}: {config.matcher} / {config.depth} depth ({len(records)} pairs)")
    times = [r["time_s"] for r in records]
    im_times = list(image_times(records).values())
    doc = {
        "dataset": dataset, "root": None if root is None else os.path.abspath(root),
        "preset": preset, "seed": seed,
        "depth_noise": None if noise.exact else noise.spec(), "setting": setting,
        "counts": {**counts, "bop_csv_rows": n_csv},
        "pair_stats": jsonable(pairs.stats), "pair_meta": jsonable(pairs.meta),
        "overall": overall, "by_bin": by_bin,
        "by_object": {str(k): v for k, v in by_obj.items()},
        "object_names": {str(k): v for k, v in names.items()},
        "bop_results": {"method": bop_method_name(config), "dataset": ident[0],
                        "split": ident[1], "split_type": ident[2]},
        "time_s_per_pair_median": float(np.median(times)) if times else None,
        "time_s_per_image_median": float(np.median(im_times)) if im_times else None,
        "wall_s": wall,
        "runtime": _runtime(mesh),
    }
    if dataset == "synthetic":
        doc["image_hw"] = list(pairs.hw)
    gmd = None
    if preset == "viewpoint-gap":
        gdoc, gmd = viewpoint_gap_table(records)
        files["viewpoint_gap_md"] = os.path.join(out, "viewpoint_gap.md")
        files["viewpoint_gap_json"] = os.path.join(out, "viewpoint_gap.json")
        files["viewpoint_gap_plot"] = os.path.join(out, "viewpoint_gap.png")
        title = (f"Viewpoint gap ({config.matcher} / {config.depth} depth, "
                 f"{pairs.meta.get('pairs_per_angle', '?')} pairs per cell)")
        if writer:
            write_text(files["viewpoint_gap_md"], f"# {title}\n\nRecalls in percent.\n\n{gmd}\n")
            write_json(files["viewpoint_gap_json"], gdoc)
            plot_viewpoint_gap(gdoc, files["viewpoint_gap_plot"], title)
        doc["viewpoint_gap"] = gdoc
    md = summary_markdown(doc, gmd, _gap_frame(pairs))
    files["summary_json"] = os.path.join(out, "summary.json")
    files["summary_md"] = os.path.join(out, "summary.md")
    doc["files"] = files
    if writer:
        write_text(files["summary_md"], md)
        write_json(files["summary_json"], doc)
    if verbose and writer:
        print(md)
        print(f"wrote {out}")
    return doc


def _runtime(mesh) -> dict:
    """How the evaluation ran (not part of its results): devices and processes."""
    if mesh is None:
        return {"devices": 1, "processes": 1, "platform": None}
    import jax

    return {"devices": int(mesh.devices.size), "processes": int(jax.process_count()),
            "platform": mesh.devices.flat[0].platform}


def _sweep(dataset: str, out: str, kw: dict) -> dict:
    """The ``depth-noise`` preset: :func:`run` once per condition, then the sweep table."""
    from singref6d_jax.data.depth_noise import DEPTH_NOISE_CONDITIONS

    docs = {}
    for name, noise in DEPTH_NOISE_CONDITIONS.items():
        docs[name] = run(dataset, out=os.path.join(out, name), depth_noise=noise, **kw)
    md = sweep_markdown(docs)
    files = {"sweep_md": os.path.join(out, "sweep.md"),
             "sweep_json": os.path.join(out, "sweep.json")}
    writer = kw.get("devices") is None or _process_index() == 0
    if writer:
        write_text(files["sweep_md"], md)
    doc = {"dataset": dataset, "preset": kw["preset"], "sweep": "depth-noise",
           "setting": next(iter(docs.values()))["setting"],
           "conditions": {n: {"depth_noise": d["depth_noise"], "counts": d["counts"],
                              "overall": d["overall"], "summary": d["files"]["summary_json"]}
                          for n, d in docs.items()},
           "files": files}
    if writer:
        write_json(files["sweep_json"], doc)
    if kw.get("verbose", True) and writer:
        print(md)
    return doc


def _process_index() -> int:
    import jax

    return jax.process_index()
