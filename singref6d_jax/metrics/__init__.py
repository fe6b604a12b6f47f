"""Evaluation metrics: BOP pose errors/recalls (:mod:`.pose`), the paper's depth metrics
(:mod:`.depth`) and the model depth renderer used by VSD (:mod:`.render`)."""

from singref6d_jax.metrics.depth import (D_MAX, D_MIN, DEPTH_METRIC_KEYS, depth_metrics,
                                         depth_metrics_jnp, mean_depth_metrics)
from singref6d_jax.metrics.pose import (ADD_THRESHOLD, MAX_SYM_DISC_STEP, MSPD_THRESHOLDS,
                                        MSSD_THRESHOLDS, VSD_DELTA, VSD_TAUS, VSD_THRESHOLDS,
                                        EvalModel, add_error, adds_error, mspd_error,
                                        mssd_error, points_diameter, pose_errors, recall,
                                        rotation_error_rad, summarize, summarize_by,
                                        symmetry_transforms,
                                        translation_error_m, vsd_error, vsd_from_depths)
from singref6d_jax.metrics.render import depth_to_distance, render_depth

__all__ = [
    "D_MAX", "D_MIN", "DEPTH_METRIC_KEYS", "depth_metrics", "depth_metrics_jnp",
    "mean_depth_metrics",
    "ADD_THRESHOLD", "MAX_SYM_DISC_STEP", "MSPD_THRESHOLDS", "MSSD_THRESHOLDS", "VSD_DELTA",
    "VSD_TAUS", "VSD_THRESHOLDS", "EvalModel", "add_error", "adds_error", "mspd_error",
    "mssd_error", "points_diameter", "pose_errors", "recall", "rotation_error_rad",
    "summarize", "summarize_by", "symmetry_transforms", "translation_error_m", "vsd_error",
    "vsd_from_depths", "depth_to_distance", "render_depth",
]
