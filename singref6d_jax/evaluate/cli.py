"""The command line of ``scripts/evaluate.py``: :func:`add_eval_args` (the options),
:func:`pipeline_from_args` (``(PipelineConfig, params)`` of a depth/matcher/registration
setting, weights loaded only when the setting needs them) and :func:`main` (parse, then
:func:`~singref6d_jax.evaluate.loop.run`, given the weights to record: the summary's
``setting`` names the registration that ran and the weights given).
"""

from __future__ import annotations

import dataclasses
import os
from typing import Callable

from singref6d_jax.evaluate.loop import SWEEP_PRESETS, run
from singref6d_jax.evaluate.pairs import DATASETS, PRESETS
from singref6d_jax.devices import add_device_args, setup_devices
from singref6d_jax.registration import REGISTRATIONS, resolve_registration

__all__ = ["add_eval_args", "pipeline_from_args", "main"]


# the weight arguments resolved to a converted .npz, and the weights kind of each
_WEIGHT_KINDS = {"depth_weights": "depth", "loftr_weights": "loftr",
                 "pointdsc_weights": "pointdsc"}


def pipeline_from_args(depth: str = "oracle", matcher: str = "sift", *,
                       depth_weights: str | None = None, scaler_ckpt: str | None = None,
                       loftr_weights: str | None = None, depth_prior: bool = False,
                       registration: str = "ransac", pointdsc_weights: str | None = None,
                       load_params: Callable | None = None):
    """``(PipelineConfig, params)`` for a depth/matcher/registration setting.

    Oracle depth + SIFT + RANSAC needs no weights (``params=None``). Otherwise the weight
    files the setting needs must be given (``depth="learned"``: ``depth_weights``,
    optionally ``scaler_ckpt`` (without it the scalers are untrained, i.e. vanilla DAv2);
    ``matcher="loftr"``: ``loftr_weights``; ``registration="pointdsc"``:
    ``pointdsc_weights``), each a converted ``.npz``, an official file or a registry name
    (:func:`singref6d_jax.weights.resolve_weights`), and are read by
    ``singref6d_jax.load_params(depth_weights=..., scaler_ckpt=..., loftr_weights=...)``
    (plus ``pointdsc_weights=...`` for PointDSC; imported only then; ``load_params``
    replaces it, same signature), which returns ``(params, PipelineConfig)`` with the model
    configs read from the weights' sidecars; ``depth``, ``matcher``, ``depth_prior`` and
    ``registration`` are then set on that config. ``pointdsc_weights`` with
    ``registration="ransac"`` is an error (a contradiction, not silently ignored).
    """
    from singref6d_jax.pipeline import DEPTH_SOURCES, MATCHERS, REGISTRATIONS, PipelineConfig

    if depth not in DEPTH_SOURCES:
        raise ValueError(f"depth: got {depth!r}, expected one of {DEPTH_SOURCES}")
    if matcher not in MATCHERS:
        raise ValueError(f"matcher: got {matcher!r}, expected one of {MATCHERS}")
    if registration not in REGISTRATIONS:
        raise ValueError(f"registration: got {registration!r}, expected one of "
                         f"{REGISTRATIONS}")
    if registration != "pointdsc" and pointdsc_weights is not None:
        raise ValueError(f"pointdsc_weights: got {pointdsc_weights!r} with registration="
                         f"{registration!r}, expected registration='pointdsc' "
                         "(--registration pointdsc) or no PointDSC weights")
    need = []
    if depth == "learned":
        need += [("depth_weights", depth_weights)]
        if scaler_ckpt is not None:
            need += [("scaler_ckpt", scaler_ckpt)]
    if matcher == "loftr":
        need += [("loftr_weights", loftr_weights)]
    if registration == "pointdsc":
        need += [("pointdsc_weights", pointdsc_weights)]
    resolved = {}
    for name, v in need:
        if v is None:
            raise ValueError(f"{name}: got None, expected a weight file for depth={depth!r}, "
                             f"matcher={matcher!r}, registration={registration!r} "
                             f"(--{name.replace('_', '-')})")
        if name != "scaler_ckpt" and not (str(v).endswith(".npz") and os.path.exists(v)):
            # a registry name, hf:// spec or official file -> its converted .npz
            from singref6d_jax.weights import WeightsNotCachedError, resolve_weights

            try:
                v = str(resolve_weights(v, _WEIGHT_KINDS[name], what=name))
            except WeightsNotCachedError:
                raise
            except FileNotFoundError:
                raise ValueError(f"{name}: got {v!r}, which does not exist") from None
        if not os.path.exists(v):
            raise ValueError(f"{name}: got {v!r}, which does not exist")
        resolved[name] = v
    if not need:
        return PipelineConfig(depth=depth, matcher=matcher, depth_prior=depth_prior), None
    if load_params is None:
        from singref6d_jax.params import load_params
    kw = {} if registration != "pointdsc" else {"pointdsc_weights": resolved["pointdsc_weights"]}
    got = load_params(depth_weights=resolved.get("depth_weights"),
                      scaler_ckpt=resolved.get("scaler_ckpt"),
                      loftr_weights=resolved.get("loftr_weights"), **kw)
    if not (isinstance(got, tuple) and len(got) == 2 and isinstance(got[1], PipelineConfig)):
        what = (f"a {len(got)}-tuple of ({', '.join(type(g).__name__ for g in got)})"
                if isinstance(got, tuple) else f"a {type(got).__name__}")
        raise ValueError(f"load_params: returned {what}, expected (params, PipelineConfig) "
                         "as singref6d_jax.load_params returns")
    params, base = got
    return base.replace(depth=depth, matcher=matcher, depth_prior=depth_prior,
                        registration=registration), params


def add_eval_args(p):
    """Register the evaluation options on an ``argparse`` parser."""
    p.add_argument("--dataset", default="synthetic", choices=DATASETS)
    p.add_argument("--root", default=None, help="dataset directory (not for synthetic)")
    p.add_argument("--out", default="outputs/eval", help="output folder")
    p.add_argument("--pairs", type=int, default=40,
                   help="query/reference pairs (preset viewpoint-gap: per axis and angle)")
    p.add_argument("--seed", type=int, default=0, help="pair sampling and RANSAC seed")
    p.add_argument("--depth", default="oracle", choices=("oracle", "learned"))
    p.add_argument("--matcher", default="sift", choices=("sift", "loftr"))
    p.add_argument("--sift-affine-tilt", type=int, default=None, metavar="T",
                   help="SIFT matcher: 0 = plain SIFT (the paper's SIFT baseline; the "
                   "default), T >= 1 = ASIFT, SIFT also on views with simulated tilts up to "
                   "T (4: many more matches beyond a 45-degree viewpoint gap, at about 16x "
                   "the matching time)")
    p.add_argument("--depth-weights", default=None,
                   help="DAv2 weights: converted .npz, official file, registry name (weights list)")
    p.add_argument("--scaler-ckpt", default=None, help="token-scaler checkpoint directory")
    p.add_argument("--loftr-weights", default=None,
                   help="LoFTR weights: converted .npz, official file, registry name (weights list)")
    p.add_argument("--registration", default=None, choices=REGISTRATIONS,
                   help="the robust registration of the matches: ransac (our weighted-"
                   "Procrustes RANSAC) or pointdsc (the paper's learned PointDSC, needs "
                   "--pointdsc-weights; with the dense verification its pose and seeds join "
                   "RANSAC's hypotheses, with --no-verify its pose alone is the estimate); "
                   "default: pointdsc when --pointdsc-weights is given, else ransac")
    p.add_argument("--pointdsc-weights", default=None,
                   help="PointDSC weights: converted or trained .npz, official model_best.pkl, "
                   "registry name (pointdsc-3dmatch, pointdsc-kitti); implies --registration "
                   "pointdsc")
    p.add_argument("--depth-prior", action="store_true",
                   help="refine learned depth with the dataset depth (paper's depth prior)")
    p.add_argument("--no-verify", action="store_true",
                   help="no dense verification: match-only RANSAC (the paper's pose stage), "
                   "or PointDSC's pose alone with --registration pointdsc")
    p.add_argument("--depth-error", type=float, default=None,
                   help="relative depth error the pose stage models (PipelineConfig."
                   "depth_error; default: 0 for oracle depth, 0.03 for learned depth)")
    p.add_argument("--precision", default="float32", choices=("auto", "float32", "bfloat16"),
                   help="compute dtype of the learned networks (DAv2, token scalers, LoFTR): "
                   "float32 (default), bfloat16 (mixed precision) or auto (bf16 where the "
                   "hardware has native bf16); geometry and pose are float32 always")
    p.add_argument("--preset", default=None, choices=PRESETS + SWEEP_PRESETS, action="append",
                   help="viewpoint-gap: the paper's viewpoint-gap pairs; depth-noise: run once "
                   "per depth-error condition (exact, mild, typical, poor) into OUT/CONDITION "
                   "and write OUT/sweep.md; both may be given")
    p.add_argument("--depth-noise", default=None, metavar="SPEC",
                   help="corrupt the depth the pose stage sees, as a monocular model errs: "
                   "'scale=S,smooth=B,noise=N' (per-view scale error, opposite in the two "
                   "views; smooth distortion amplitude; per-pixel noise; fractions of the "
                   "depth) or exact / mild / typical / poor; seeded by --seed; ground truth "
                   "and the VSD test depth untouched")
    p.add_argument("--angles", type=float, nargs="+", default=None,
                   help="viewpoint-gap angles in degrees (default 15 30 45 60 75 90 120 150)")
    p.add_argument("--gap-frame", default="world", choices=("world", "camera"),
                   help="viewpoint-gap rotation axes: world (paper) or reference camera")
    p.add_argument("--pair-list", default=None, help="reuse a saved pairs.json")
    p.add_argument("--batch-size", type=int, default=4)
    p.add_argument("--size", type=int, nargs=2, default=(480, 640), metavar=("H", "W"),
                   help="synthetic image size")
    p.add_argument("--split", default=None, help="dataset split folder (default bop: test, "
                   "real275: real_test; clearpose has none)")
    p.add_argument("--models-dir", default=None,
                   help="model directory (bop: models_eval if present else models; "
                   "clearpose: ROOT/model)")
    p.add_argument("--obj-names", default=None,
                   help="JSON {id: name}: clearpose: {class_index: model name} to find "
                   "ROOT/model meshes; bop: object names for the tables")
    p.add_argument("--sensor", default=None,
                   help="bop: per-sensor (BOP24) layout, e.g. photoneo: scene_camera_SENSOR"
                   ".json, rgb_SENSOR/, depth_SENSOR/, mask_visib_SENSOR/")
    p.add_argument("--dataset-name", default=None,
                   help="bop: dataset name for the results file (default: ROOT's folder "
                   "name, e.g. tyol, itodd)")
    p.add_argument("--min-visib-fract", type=float, default=0.0)
    p.add_argument("--no-progress", action="store_true")
    add_device_args(p, "run on N devices (or all), --batch-size pairs on each per call; the "
                       "results are those of a one-device run (default: JAX's default "
                       "device)")
    return p


def main(argv=None) -> dict:
    """Parse the command line (see :func:`add_eval_args`) and :func:`~.loop.run` (given
    ``weights``: the weight options as given, ``None`` for the parts the setting does not
    run); returns its summary document."""
    import argparse

    args = add_eval_args(argparse.ArgumentParser(
        description="SingRef6D-JAX evaluation (BOP metrics)")).parse_args(argv)
    registration = resolve_registration(args.registration, args.pointdsc_weights)
    if args.sift_affine_tilt is not None and args.matcher != "sift":
        raise ValueError(f"--sift-affine-tilt: got {args.sift_affine_tilt} with --matcher "
                         f"{args.matcher}, expected it only with --matcher sift")
    devices = setup_devices(args)
    config, params = pipeline_from_args(args.depth, args.matcher,
                                        depth_weights=args.depth_weights,
                                        scaler_ckpt=args.scaler_ckpt,
                                        loftr_weights=args.loftr_weights,
                                        depth_prior=args.depth_prior,
                                        registration=registration,
                                        pointdsc_weights=args.pointdsc_weights)
    if args.no_verify:
        config = config.replace(verify=None)
    if args.depth_error is not None:
        config = config.replace(depth_error=args.depth_error)
    if args.sift_affine_tilt is not None:
        config = config.replace(sift=dataclasses.replace(config.sift,
                                                         affine_tilt=args.sift_affine_tilt))
    config = config.replace(precision=args.precision)
    lk = {}
    if args.split is not None:
        lk["split"] = args.split
    if args.models_dir is not None:
        lk["models_dir"] = args.models_dir
    if args.obj_names is not None:
        if args.dataset not in ("clearpose", "bop"):
            raise ValueError(f"--obj-names: only for datasets 'clearpose' and 'bop', got "
                             f"{args.dataset!r}")
        from singref6d_jax.data.bop import load_obj_names

        lk["obj_names"] = load_obj_names(args.obj_names)
    for flag, key in (("--sensor", "sensor"), ("--dataset-name", "dataset_name")):
        v = getattr(args, key)
        if v is not None:
            if args.dataset != "bop":
                raise ValueError(f"{flag}: only for dataset 'bop', got {args.dataset!r}")
            lk[key] = v
    weights = {"depth": args.depth_weights if args.depth == "learned" else None,
               "scaler": args.scaler_ckpt if args.depth == "learned" else None,
               "loftr": args.loftr_weights if args.matcher == "loftr" else None,
               "pointdsc": args.pointdsc_weights if registration == "pointdsc" else None}
    return run(args.dataset, root=args.root, out=args.out, n_pairs=args.pairs,
               seed=args.seed, config=config, params=params, preset=args.preset,
               pair_list=args.pair_list, batch_size=args.batch_size, hw=tuple(args.size),
               angles=args.angles, gap_frame=args.gap_frame,
               min_visib_fract=args.min_visib_fract, loader_kwargs=lk,
               progress=not args.no_progress, depth_noise=args.depth_noise, devices=devices,
               weights=weights)
