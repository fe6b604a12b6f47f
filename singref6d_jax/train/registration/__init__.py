"""Training PointDSC (Bai et al., CVPR 2021; :mod:`singref6d_jax.models.pointdsc`) in JAX
with optax, on correspondence sets from our synthetic scenes (issue #30).

One concept per module:

========== ===============================================================================
``losses`` the official losses (classification, spectral matching, transformation) on
           padded slots, inlier precision / recall / F1, registration recall
``data``   correspondence sets: synthetic pairs -> crop -> SIFT -> back-projection (exact
           or corrupted depth) -> labels by the ground-truth pose, padded; the ``.npz``
           dataset file; the official augmentation (JAX)
``config`` :class:`RegistrationTrainConfig` (the 3DMatch release's settings by default)
``loop``   optimizer (PyTorch Adam with L2 decay, per-epoch exponential lr), jitted train /
           validation steps, :func:`run` (Orbax checkpoints, exact resume, logs, best and
           final weights exported with :func:`singref6d_jax.models.pointdsc.save`)
``cli``    :func:`main` of ``scripts/train_pointdsc.py`` (``--make-data``, ``--data``,
           ``--smoke``)
========== ===============================================================================
"""

from singref6d_jax.train.registration.config import (RegistrationTrainConfig, config_from_dict,
                                                     config_to_dict)
from singref6d_jax.train.registration.data import (EVAL_SEEDS, TRAIN_SEED, VAL_SEED,
                                                   AugmentConfig, CorrespondenceConfig, augment,
                                                   gt_labels, load_dataset, make_dataset,
                                                   pair_correspondences, save_dataset)
from singref6d_jax.train.registration.losses import (classification_loss,
                                                     classification_metrics,
                                                     registration_metrics,
                                                     spectral_matching_loss,
                                                     transformation_loss)
from singref6d_jax.train.registration.loop import (RunResult, init_state, make_eval_step,
                                                   make_optimizer, make_train_step, run,
                                                   validate)

__all__ = [
    "RegistrationTrainConfig", "config_to_dict", "config_from_dict", "AugmentConfig",
    "CorrespondenceConfig", "TRAIN_SEED", "VAL_SEED", "EVAL_SEEDS", "augment", "gt_labels",
    "pair_correspondences", "make_dataset", "save_dataset", "load_dataset",
    "classification_loss", "spectral_matching_loss", "transformation_loss",
    "classification_metrics", "registration_metrics", "make_optimizer", "init_state",
    "make_train_step", "make_eval_step", "validate", "RunResult", "run",
]
