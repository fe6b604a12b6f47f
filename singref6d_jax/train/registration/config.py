"""The settings of a PointDSC training run (:class:`RegistrationTrainConfig`), defaults from
the official 3DMatch release (``snapshot/PointDSC_3DMatch_release/config.json``).

Release settings kept: Adam, ``lr`` 1e-4, ``weight_decay`` 1e-6 (PyTorch Adam's L2 term:
``grad + wd * param`` before the moments), ``ExpLR`` with ``gamma`` 0.99 stepped once per
epoch, ``balanced`` false, loss weights classification 1 / spectral matching 1 /
transformation 0 (from ``transformation_loss_start_epoch`` 0), batch 16, augmentation
rotation 1.0 / axes 3 / translation 0.5, the best checkpoint by validation registration
recall, and a step whose gradients are not finite skipped. The release's registration
thresholds are 15 degrees and 30 cm in 3DMatch units; our points enter the network
multiplied by ``input_scale`` (10: 0.1 model units = 1 cm), so the same thresholds in
model units are 15 degrees and 3 cm on the object (``te_thre_m`` 0.03). A stricter pair
(``strict_re_deg`` 5, ``strict_te_m`` 0.01) is reported beside it, the accuracy an object
pose needs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Mapping

from singref6d_jax.models.pointdsc import PointDSCConfig
from singref6d_jax.train.registration.data import AugmentConfig

__all__ = ["RegistrationTrainConfig", "config_to_dict", "config_from_dict"]


@dataclass(frozen=True)
class RegistrationTrainConfig:
    """One training run.

    model: :class:`~singref6d_jax.models.pointdsc.PointDSCConfig` (architecture and the test
      settings stored with the exported weights).
    augment: :class:`~singref6d_jax.train.registration.data.AugmentConfig` of the train
      batches (validation sees the pairs as they are, the pipeline's distribution).
    batch_size, epochs, max_steps (0 = epochs x steps per epoch), lr, weight_decay,
    lr_gamma (per epoch), balanced, w_classification, w_spectral, w_transformation,
    transformation_start_epoch: the release's meaning.
    re_thre_deg, te_thre_m: registration recall thresholds (module docstring);
    strict_re_deg, strict_te_m: the stricter pair.
    seed: init, data order and augmentation. out_dir: outputs. resume: continue from the
    newest checkpoint in ``out_dir/checkpoints``. ckpt_every: steps between checkpoints
    (0 = at each epoch end). keep_last: checkpoints kept. log_every: steps per train log
    row. eval_every: epochs between validations (0 = at the end only). eval_at_start: also
    validate the initial weights (the official trainer does). progress: a tqdm bar.
    """
    model: PointDSCConfig = field(default_factory=PointDSCConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    batch_size: int = 16
    epochs: int = 50
    max_steps: int = 0
    lr: float = 1e-4
    weight_decay: float = 1e-6
    lr_gamma: float = 0.99
    balanced: bool = False
    w_classification: float = 1.0
    w_spectral: float = 1.0
    w_transformation: float = 0.0
    transformation_start_epoch: int = 0
    re_thre_deg: float = 15.0
    te_thre_m: float = 0.03
    strict_re_deg: float = 5.0
    strict_te_m: float = 0.01
    seed: int = 0
    out_dir: str = "runs/pointdsc"
    resume: bool = True
    ckpt_every: int = 0
    keep_last: int = 2
    log_every: int = 10
    eval_every: int = 1
    eval_at_start: bool = True
    progress: bool = False

    def __post_init__(self):
        if not isinstance(self.model, PointDSCConfig):
            raise ValueError(f"model: got {type(self.model).__name__}, expected PointDSCConfig")
        if not isinstance(self.augment, AugmentConfig):
            raise ValueError(f"augment: got {type(self.augment).__name__}, expected "
                             "AugmentConfig")
        for name in ("batch_size", "epochs", "log_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: got {getattr(self, name)}, expected >= 1")
        for name in ("max_steps", "ckpt_every", "eval_every"):
            if int(getattr(self, name)) < 0:
                raise ValueError(f"{name}: got {getattr(self, name)}, expected >= 0")
        if self.keep_last < 1:
            raise ValueError(f"keep_last: got {self.keep_last}, expected >= 1")
        if not self.lr > 0 or not 0 < self.lr_gamma <= 1 or self.weight_decay < 0:
            raise ValueError(f"lr {self.lr}, lr_gamma {self.lr_gamma}, weight_decay "
                             f"{self.weight_decay}: expected lr > 0, 0 < gamma <= 1, wd >= 0")

    def replace(self, **kw) -> "RegistrationTrainConfig":
        return dataclasses.replace(self, **kw)


def config_to_dict(cfg: RegistrationTrainConfig) -> dict[str, Any]:
    """JSON-able ``{field: value}`` with ``model`` and ``augment`` as nested dicts."""
    d = {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}
    d["model"] = cfg.model.to_dict()
    d["augment"] = cfg.augment.to_dict()
    return d


def config_from_dict(d: Mapping[str, Any]) -> RegistrationTrainConfig:
    """Inverse of :func:`config_to_dict` (unknown keys raise ``ValueError``)."""
    d = dict(d)
    names = {f.name for f in dataclasses.fields(RegistrationTrainConfig)}
    unknown = sorted(set(d) - names)
    if unknown:
        raise ValueError(f"config: unknown keys {unknown}, expected some of {sorted(names)}")
    if "model" in d:
        d["model"] = PointDSCConfig.from_dict(d["model"])
    if "augment" in d:
        d["augment"] = AugmentConfig(**d["augment"])
    return RegistrationTrainConfig(**d)
