"""``load_params``: the pipeline's parameter tree from converted / trained weight files."""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Optional

import jax

__all__ = ["load_params", "load_scaler"]

SCALER_KIND = "singref_scaler"


def _scaler_file(path) -> Path:
    """The ``scaler.npz`` that ``scaler_ckpt`` names: the file itself, the run directory
    holding it, or the path without its ``.npz`` suffix. ``FileNotFoundError`` /
    ``ValueError`` saying which of these was wrong (never a rewritten path)."""
    p = Path(path).expanduser()
    if p.is_dir():
        f = p / "scaler.npz"
        if not f.is_file():
            found = sorted(x.name for x in p.glob("*.npz"))[:5]
            raise FileNotFoundError(
                f"scaler_ckpt: directory {p} holds no scaler.npz, expected the run directory "
                "written by scripts/train.py (or the scaler .npz file itself)"
                + (f"; .npz files there: {', '.join(found)}" if found else ""))
        return f
    suffix = p.suffix.lower()
    if suffix == ".npz":
        if not p.is_file():
            raise FileNotFoundError(f"scaler_ckpt: file not found: {p}")
        return p
    if suffix in (".pth", ".pt", ".ckpt", ".safetensors", ".bin"):
        raise ValueError(f"scaler_ckpt: got {p}, a {suffix} file, expected the scaler.npz "
                         "written by scripts/train.py (or its run directory): trained token "
                         "scalers are ours, there is no official file to convert (the DAv2 "
                         "weights go to depth_weights)")
    if not suffix and Path(str(p) + ".npz").is_file():    # named without its suffix
        return Path(str(p) + ".npz")
    if p.exists():
        raise ValueError(f"scaler_ckpt: got {p}, expected a .npz written by scripts/train.py "
                         "(scaler.npz) or its run directory")
    raise FileNotFoundError(f"scaler_ckpt: file not found: {p}")


_CONVERT_HINT = {
    "depth": "python scripts/convert_weights.py depth --src {src} --out {out} [--encoder E] "
             "[--metric --max-depth M] [--num-heads N --layers a,b,c,d]",
    "loftr": "singref6d weights convert {src} --kind loftr --out {out}",
    "pointdsc": "singref6d weights convert {src} --kind pointdsc --out {out}",
}


def _resolve_converting(spec, kind: str):
    """:func:`~singref6d_jax.weights.resolve_weights`; an official file that cannot be
    converted with the options its name implies raises ``ValueError`` naming the argument,
    the file, the converter's reason and the command that converts it by hand."""
    from singref6d_jax.weights import RAW_SUFFIXES, resolve_weights

    what = f"{kind}_weights"
    p = Path(str(spec)).expanduser()
    if p.suffix.lower() not in RAW_SUFFIXES or not p.is_file():
        return resolve_weights(spec, kind, what=what)
    from singref6d_jax.checkpoint import CheckpointFileError

    try:
        return resolve_weights(spec, kind, what=what)
    except CheckpointFileError:
        raise                      # an unreadable file: converting it by hand cannot help
    except (ValueError, KeyError) as e:
        hint = _CONVERT_HINT[kind].format(src=p, out=p.with_suffix(".npz"))
        raise ValueError(f"{what}: {p}: could not be converted automatically ({e}); convert "
                         f"it by hand with `{hint}` and pass the .npz") from e


def load_scaler(path, depth_cfg):
    """Trained token scalers + dynamic scale layer (``scaler.npz`` written by
    ``scripts/train.py``, or the run directory holding it) for the DAv2 architecture
    ``depth_cfg``. Returns ``(scaler params, SingRefDepthConfig)``; raises ``ValueError`` when
    the scalers were trained for another architecture and ``CheckpointMismatchError``
    listing missing / unexpected / mis-shaped leaves."""
    from singref6d_jax.checkpoint import check_exact_keys, load_npz, shape_tree
    from singref6d_jax.models import singref_depth as sd
    from singref6d_jax.models.depth_anything import DepthAnythingConfig
    from singref6d_jax.models.token_scaler import TokenScalerConfig

    p = _scaler_file(path)
    params, conf = load_npz(p, kind=SCALER_KIND)
    trained = DepthAnythingConfig.from_dict(conf["depth"]) if "depth" in conf else None
    if trained is not None:
        arch = ("encoder", "embed_dim", "depth", "features", "out_channels", "layer_idx")
        diff = [f for f in arch if getattr(trained, f) != getattr(depth_cfg, f)]
        if diff:
            raise ValueError(f"scaler_ckpt {p}: got scalers trained for a DAv2 with "
                             + ", ".join(f"{f}={getattr(trained, f)}" for f in diff)
                             + ", expected the loaded depth weights' "
                             + ", ".join(f"{f}={getattr(depth_cfg, f)}" for f in diff))
        # the trained run's head (metric, max_depth) is what the scalers were fitted to
        depth_cfg = depth_cfg.replace(metric=trained.metric, max_depth=trained.max_depth)
    sc = conf.get("scaler", {})
    scfg = TokenScalerConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in sc.items()})
    cfg = sd.SingRefDepthConfig(depth=depth_cfg, scaler=scfg,
                                use_token_scaler=bool(conf.get("use_token_scaler", True)),
                                use_dynamic_scale=bool(conf.get("use_dynamic_scale", True)))
    want = jax.eval_shape(lambda k: sd._init_scaler(k, cfg), jax.random.PRNGKey(0))
    check_exact_keys(shape_tree(want), shape_tree(params), f"scaler_ckpt {p}")
    return jax.tree_util.tree_map(jax.numpy.asarray, params), cfg


def load_params(depth_weights=None, scaler_ckpt=None, loftr_weights=None, *,
                pointdsc_weights=None, depth_prior: bool = False,
                max_depth: Optional[float] = None, seed: int = 0, **pipeline_overrides):
    """Build ``params = {"depth", "scaler", "matcher", "pointdsc"}`` and the matching
    ``PipelineConfig``.

    Args:
      depth_weights: Depth-Anything-V2 weights: a converted ``.npz``, an official file
        (converted once into the cache), a registry name (``dav2-metric-hypersim-vits``) or
        ``hf://owner/repo/file[@rev]`` (:func:`singref6d_jax.weights.resolve_weights`).
        ``None``: the pipeline uses oracle depth from the batch.
      scaler_ckpt: trained scalers (``scaler.npz`` or its run directory). ``None`` with
        depth weights: fresh zero-initialised scalers, i.e. exactly the vanilla DAv2 output
        (a warning says so).
      loftr_weights: LoFTR weights, in the same forms (``loftr-outdoor``). ``None``: SIFT.
      pointdsc_weights: PointDSC weights (``pointdsc-3dmatch``, an official
        ``model_best.pkl``, a converted or trained ``.npz``): sets
        ``registration="pointdsc"``. ``None``: RANSAC.
      depth_prior: refine the learned depth with the batch's raw depth when present.
      max_depth: metric range used when ``depth_weights`` is a relative (disparity)
        checkpoint (the paper's depth scale, 19.0, by default).
      pipeline_overrides: further ``PipelineConfig`` fields (``crop_size``, ``ransac``...).
    Returns:
      ``(params, PipelineConfig)``. Raises ``FileNotFoundError`` for a missing file and
      ``ValueError`` (``CheckpointMismatchError``) for a mismatched one; never loads
      partially.
    """
    from singref6d_jax.pipeline import PipelineConfig

    params: dict = {}
    kw: dict = dict(pipeline_overrides)
    if scaler_ckpt is not None and depth_weights is None:
        raise ValueError("scaler_ckpt: got a scaler checkpoint without depth_weights, expected "
                         "the DAv2 weights it modulates as well")
    if scaler_ckpt is not None:
        _scaler_file(scaler_ckpt)             # a wrong path fails before any weights load
    if depth_weights is not None:
        from singref6d_jax.models import depth_anything as dav2
        from singref6d_jax.models import singref_depth as sd

        dparams, dcfg = dav2.load(_resolve_converting(depth_weights, "depth"))
        if not dcfg.metric:
            md = sd.PAPER_MAX_DEPTH if max_depth is None else float(max_depth)
            warnings.warn(f"depth_weights: a relative (disparity) checkpoint; using the metric "
                          f"head (sigmoid x {md} m)", RuntimeWarning)
            dcfg = dcfg.replace(metric=True, max_depth=md)
        if scaler_ckpt is not None:
            scaler, mcfg = load_scaler(scaler_ckpt, dcfg)
        else:
            warnings.warn("scaler_ckpt: none given; using untrained (zero-initialised) token "
                          "scalers, i.e. the vanilla Depth-Anything-V2 prediction", RuntimeWarning)
            mcfg = sd.SingRefDepthConfig(depth=dcfg)
            scaler = sd.init(jax.random.PRNGKey(seed), mcfg, depth_params=dparams)["scaler"]
        params["depth"], params["scaler"] = dparams, scaler
        kw.update(depth="learned", depth_model=mcfg, depth_prior=depth_prior)
    else:
        kw.setdefault("depth", "oracle")
    if loftr_weights is not None:
        from singref6d_jax.models.loftr import load as load_loftr

        params["matcher"], lcfg = load_loftr(_resolve_converting(loftr_weights, "loftr"))
        kw.update(matcher="loftr", loftr=lcfg)
    else:
        kw.setdefault("matcher", "sift")
    if pointdsc_weights is not None:
        from singref6d_jax.models import pointdsc

        params["pointdsc"], pcfg = pointdsc.load(_resolve_converting(pointdsc_weights,
                                                                     "pointdsc"))
        kw.update(registration="pointdsc", pointdsc=pcfg)
    return params, PipelineConfig(**kw)
