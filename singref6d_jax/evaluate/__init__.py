"""Evaluation as in the paper: query/reference pairs -> :func:`~singref6d_jax.pipeline.infer`
-> BOP pose errors -> results CSV, summary tables and plots.

Datasets (``DATASETS``):

* ``"bop"`` (e.g. Toyota-Light), ``"real275"`` (NOCS) and ``"clearpose"``: frames indexed by
  the loaders of :mod:`singref6d_jax.data` (opened by
  :func:`singref6d_jax.data.registry.open_dataset`), pairs drawn by
  :func:`singref6d_jax.data.pairs.build_pairs` (same object, different scene; fixed seed)
  or read back from a saved pair list;
* ``"synthetic"``: pairs rendered on the fly by :mod:`singref6d_jax.data.synthetic` (no
  files needed), described by :class:`SyntheticPairSpec` lists that are saved and
  reloadable like the dataset pair lists. The default set (:func:`synthetic_specs`)
  rotates the camera about a random axis through the object by an angle uniform in
  ``[0, 180)`` degrees, so every viewpoint bin is populated.

The **viewpoint-gap preset** (:func:`viewpoint_gap_specs`) reproduces the appendix study
"Influences of Query-Reference Viewpoint Gap": the reference camera looks down at the
object from the ``(1, 1, 1)`` direction of a Z-up world frame (the object frame of the
synthetic generator), and the query camera is that camera rotated by ``alpha`` about the
world ``X`` or ``Z`` axis through the object, ``alpha`` in 15, 30, 45, 60, 75, 90, 120,
150 degrees. (The paper places the camera at ``(1, 1, 1)`` metres; our synthetic objects
are ~0.1 m, so the camera sits on that ray at 0.45 m to fill the 256 x 256 crop.)

Per pair, the errors are :func:`singref6d_jax.metrics.pose.pose_errors` of the estimate
``T_query`` against the query's ground truth, VSD against the query's **test depth** (the
dataset's ground-truth depth image; the rendered depth for synthetic pairs). A pair whose
estimate is not valid (``valid=False``) is kept and scored as a failure (infinite errors,
VSD 1). Nothing is skipped: ``counts`` reports pairs ``attempted`` / ``valid`` / ``failed``,
the failures by :mod:`~singref6d_jax.status` (``failures_by_status``, adding up to
``failed``) and the **false-valid** poses: valid estimates whose rotation error (to the
closest symmetric equivalent of the truth) exceeds :data:`FALSE_VALID_DEG` = 30 degrees.

Outputs of :func:`run` (under ``out``):

* ``{METHOD}_{DATASET}-{SPLIT}[-{SPLITTYPE}].csv`` — the BOP results format
  (``scene_id,im_id,obj_id,score,R,t,time``; ``R`` 9 row-major numbers, ``t`` in mm,
  space separated; ``score`` is the pipeline's ``confidence``; ``time``: the BOP per-image
  time in seconds, the same on every row of an image (:func:`image_times`)). Only
  **valid** estimates are written: in the BOP toolkit a target without an estimate counts
  as a failure, whereas a placeholder pose would be scored as if it were an estimate.
  Several pairs may share one query image (different references): BOP keeps the highest
  ``score`` per target. The file name is what bop_toolkit parses
  (``misc.parse_result_filename``): ``METHOD`` = ``singref6d-{matcher}-{depth}``
  (:func:`bop_method_name`); ``DATASET``/``SPLIT``/``SPLITTYPE`` are those of the data
  evaluated (:func:`result_identity`: a BOP dataset's folder name and split folder, e.g.
  ``singref6d-sift-oracle_tyol-test.csv``, ``..._itodd-test.csv``,
  ``..._tless-test-primesense.csv`` for ``tless/test_primesense``; the other datasets
  ``real275``, ``clearpose`` and ``synthetic`` (the rendered set) with split ``test``).
* ``per_pair.csv`` / ``per_pair.jsonl`` — every attempted pair with its reference, the
  query-reference geodesic distance and bin, ``valid``, ``status``, ``confidence``
  (= score), ``time_s`` (the pair's share of its batch's wall time), all errors and
  ``false_valid``.
* ``summary.json`` / ``summary.md`` — the paper's table layout (Matcher, Depth, AR, VSD,
  MSSD, MSPD, ADD in percent, plus pairs / valid / false valid), a "failures by status"
  table, the binned-by-viewpoint table, a per-object table (objects named by
  :func:`object_names`; ``object_names`` in the JSON) and the counts; the JSON's
  ``setting`` (matcher, depth, depth prior, crop size, verification, precision,
  ``registration`` and, when :func:`run` is given them, the ``weights``), named in words
  under ``summary.md``'s title; ``recall_curves.png`` (recall vs threshold).
* preset ``viewpoint-gap``: also ``viewpoint_gap.{md,json,png}`` (AR and ADD per axis and
  angle, the median rotation error, and false-valid counts and failures by status per
  cell), and a viewpoint-gap section in ``summary.md`` that names the rotation frame of
  the pairs (the world axis; the reference camera axis with ``gap_frame="camera"``).
* ``pairs.json`` — the pair list used (reload it with ``pair_list=``).

Modules (one concept each; imports flow ``cli -> loop -> report -> records -> pairs`` and
``loop -> io``, no cycles):

==========  ==============================================================================
``pairs``   :class:`EvalSample`, synthetic pair specs (default set and the viewpoint-gap
            preset), :class:`SyntheticPairs`, :class:`DatasetPairs` (frames from
            :func:`singref6d_jax.data.registry.open_dataset`), :func:`open_pairs`
``records`` one record per attempted pair (:func:`pair_record`), the symmetric rotation
            error, :data:`FALSE_VALID_DEG`, :func:`summarize_records`
``loop``    :func:`make_batches`, :func:`evaluate_pairs`, :func:`run` (orchestration only)
``io``      BOP results CSV write/read and file naming, ``per_pair.csv``/``.jsonl``, JSON
``report``  the markdown tables, ``summary.md``, the figures (matplotlib ``Figure`` API on an
            Agg canvas: importing or running this never changes the pyplot backend)
``cli``     :func:`add_eval_args`, :func:`pipeline_from_args`, :func:`main`
==========  ==============================================================================
"""

from singref6d_jax.evaluate.cli import add_eval_args, main, pipeline_from_args
from singref6d_jax.evaluate.io import (BOP_CSV_HEADER, bop_csv_filename, bop_method_name,
                                       image_times, jsonable, read_bop_csv, result_identity,
                                       write_bop_csv, write_json, write_per_pair)
from singref6d_jax.evaluate.loop import SWEEP_PRESETS, evaluate_pairs, make_batches, run
from singref6d_jax.evaluate.pairs import (DATASETS, PRESETS, VIEWPOINT_GAP_ANGLES,
                                          VIEWPOINT_GAP_AXES, DatasetPairs, EvalSample,
                                          SyntheticPairs, SyntheticPairSpec, load_specs,
                                          open_pairs, render_spec, save_specs, synthetic_specs,
                                          viewpoint_gap_specs)
from singref6d_jax.evaluate.records import (FAILURE_STATUSES, FALSE_VALID_DEG, ceiling_pose,
                                            pair_record, rotation_figures, summarize_records,
                                            summarize_records_by, sym_rotation_error)
from singref6d_jax.evaluate.report import (DEPTH_LABELS, MATCHER_LABELS, binned_table,
                                           failure_table, grouped_table, object_names,
                                           plot_recall_curves, plot_viewpoint_gap,
                                           rotation_table, summary_markdown, summary_table,
                                           sweep_markdown, viewpoint_gap_table)

__all__ = [
    "DATASETS", "PRESETS", "VIEWPOINT_GAP_ANGLES", "VIEWPOINT_GAP_AXES", "BOP_CSV_HEADER",
    "EvalSample", "SyntheticPairSpec", "SyntheticPairs", "DatasetPairs",
    "synthetic_specs", "viewpoint_gap_specs", "save_specs", "load_specs", "render_spec",
    "open_pairs", "make_batches", "evaluate_pairs", "pipeline_from_args",
    "write_bop_csv", "read_bop_csv", "image_times", "bop_method_name", "bop_csv_filename",
    "result_identity", "object_names", "write_per_pair", "summary_table", "binned_table",
    "grouped_table", "viewpoint_gap_table", "failure_table", "summarize_records",
    "summarize_records_by", "FALSE_VALID_DEG", "plot_recall_curves", "plot_viewpoint_gap",
    "run", "add_eval_args", "main",
    # named since the split into modules
    "FAILURE_STATUSES", "DEPTH_LABELS", "MATCHER_LABELS", "pair_record", "sym_rotation_error",
    "summary_markdown", "jsonable", "write_json",
    # the depth-error model's evaluation (issue #29)
    "SWEEP_PRESETS", "ceiling_pose", "rotation_figures", "rotation_table", "sweep_markdown",
]
