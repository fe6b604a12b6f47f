"""Reports: the markdown tables of ``summary.md`` (:func:`summary_table` in the paper's
layout, :func:`grouped_table`, :func:`failure_table`, :func:`binned_table`,
:func:`viewpoint_gap_table`, :func:`registration_line`, the whole document
:func:`summary_markdown`), object names for
the tables (:func:`object_names`) and the figures (:func:`plot_recall_curves`,
:func:`plot_viewpoint_gap`: matplotlib's ``Figure`` API on an Agg canvas, never pyplot).

Recalls are printed in percent with one decimal; ADD = ADD(S)-0.1d.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Iterable, Mapping, Sequence

import numpy as np

from singref6d_jax.data.pairs import BIN_LABELS
from singref6d_jax.evaluate.pairs import SyntheticPairs
from singref6d_jax.evaluate.records import (FALSE_VALID_DEG, summarize_records,
                                            summarize_records_by)
from singref6d_jax.metrics.pose import ADD_THRESHOLD, recall

__all__ = ["DEPTH_LABELS", "MATCHER_LABELS", "object_names", "summary_table",
           "grouped_table", "rotation_table", "failure_table", "binned_table", "viewpoint_gap_table",
           "summary_markdown", "sweep_markdown", "registration_line", "GAP_AXIS_PHRASES",
           "plot_recall_curves", "plot_viewpoint_gap"]

DEPTH_LABELS = {"oracle": "Manual (GT)", "learned": "Ours"}
MATCHER_LABELS = {"sift": "SIFT", "loftr": "Ours (depth-aware LoFTR)"}


def _pct(x) -> str:
    return f"{100.0 * x:.1f}"


def _metric_cells(s: Mapping) -> list[str]:
    return [_pct(s["ar"]), _pct(s["ar_vsd"]), _pct(s["ar_mssd"]), _pct(s["ar_mspd"]),
            _pct(s["add_0.1d"])]


def object_names(pairs, obj_ids: Iterable) -> dict:
    """``{obj_id: name}`` for the per-object tables: the loader's ``ObjectInfo.name`` where
    the dataset has one (BOP ``obj_names`` / ``models_info.json`` ``name``), the mesh kind
    for synthetic pairs (``box``, ``cylinder``, ``mug``), a string object id as it is (NOCS
    model names); otherwise ``obj_<id>``."""
    out = {}
    loader = getattr(pairs, "loader", None)
    kinds = None
    if isinstance(pairs, SyntheticPairs):
        from singref6d_jax.data.synthetic import OBJECT_KINDS as kinds
    for o in dict.fromkeys(obj_ids):
        name = None
        if loader is not None:
            info = getattr(loader, "objects", {}).get(o)
            name = getattr(info, "name", None)
        elif kinds is not None and isinstance(o, (int, np.integer)) and 1 <= o <= len(kinds):
            name = kinds[int(o) - 1]
        if name is None:
            name = o if isinstance(o, str) else f"obj_{o}"
        out[o] = str(name)
    return out


def summary_table(rows: Sequence[tuple[str, str, Mapping]]) -> str:
    """Markdown table in the paper's layout (Tables 2-3): one row per ``(matcher,
    depth, summary)``; AR, VSD, MSSD, MSPD and ADD(S)-0.1d recalls in percent, plus the
    pair counts: pairs, valid, and false valid (valid with a rotation error above
    :data:`FALSE_VALID_DEG`; ``-`` when the summary does not count them)."""
    lines = ["| Matcher | Depth | AR | VSD | MSSD | MSPD | ADD | pairs | valid | false valid |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for matcher, depth, s in rows:
        lines.append("| " + " | ".join([MATCHER_LABELS.get(matcher, matcher),
                                         DEPTH_LABELS.get(depth, depth)] + _metric_cells(s)
                                        + [str(s["count"]), str(s["valid_count"]),
                                           str(s.get("false_valid", "-"))]) + " |")
    return "\n".join(lines)


def rotation_table(s: Mapping) -> str:
    """Markdown table of the rotation-only figures of a :func:`summarize_records` summary
    (recall of valid poses within 5 / 15 / 30 degrees over all pairs, in percent; median
    rotation error of the valid poses) and, under a depth-noise condition, its ceiling (the
    AR of :func:`~singref6d_jax.evaluate.records.ceiling_pose`: the ground-truth rotation
    with the translation that the corrupted depths imply) beside the AR reached."""
    med = s.get("re_sym_deg_median")
    cells = [f"{100 * s.get(f'rot_recall_{a:g}', 0.0):.1f}" for a in (5, 15, 30)]
    cells.append("-" if med is None else f"{med:.2f}°")
    head = "| rot. recall @5° | @15° | @30° | median rot. error (valid) |"
    sep = "|---|---|---|---|"
    ce = s.get("ceiling")
    if ce is not None:
        head += " AR | ceiling AR | AR - ceiling | ceiling ADD |"
        sep += "---|---|---|---|"
        cells += [f"{100 * s['ar']:.1f}", f"{100 * ce['ar']:.1f}",
                  f"{100 * (s['ar'] - ce['ar']):+.1f}", f"{100 * ce['add_0.1d']:.1f}"]
    return "\n".join([head, sep, "| " + " | ".join(cells) + " |"])


def grouped_table(by: Mapping, label: str, order: Sequence | None = None,
                  names: Mapping | None = None) -> str:
    """Markdown table of :func:`summarize_records_by` (or ``summarize_by``) output: one row
    per group, with the false-valid count last (``-`` when not counted)."""
    lines = [f"| {label} | pairs | valid | AR | VSD | MSSD | MSPD | ADD | false valid |",
             "|---|---|---|---|---|---|---|---|---|"]
    keys = list(order) if order is not None else list(by)
    for g in keys:
        s = by.get(g)
        name = (names or {}).get(g, str(g))
        if s is None:
            lines.append(f"| {name} | 0 | 0 | - | - | - | - | - | 0 |")
            continue
        lines.append("| " + " | ".join([name, str(s["count"]), str(s["valid_count"])]
                                        + _metric_cells(s)
                                        + [str(s.get("false_valid", "-"))]) + " |")
    return "\n".join(lines)


def failure_table(counts: Mapping) -> str:
    """Markdown "failures by status" table from ``counts`` (or a summary) with
    ``failures_by_status``: one row per failure code (zeros included), then the total of
    failed pairs and the false-valid poses (valid, rotation error > :data:`FALSE_VALID_DEG`)."""
    fails = dict(counts["failures_by_status"])
    lines = ["| Status | pairs |", "|---|---|"]
    lines += [f"| {n} | {c} |" for n, c in fails.items()]
    lines += [f"| **failed (total)** | {sum(fails.values())} |",
              f"| false valid (valid, rotation error > {FALSE_VALID_DEG:g}°) | "
              f"{counts.get('false_valid', 0)} |"]
    return "\n".join(lines)


def binned_table(records: Sequence[Mapping]) -> tuple[dict, str]:
    """Summary per viewpoint bin ([0, pi/4), [pi/4, pi/2), [pi/2, 3pi/4), [3pi/4, pi]):
    ``({bin label: summary}, markdown)``; empty bins are listed with 0 pairs."""
    by = summarize_records_by(records, [r["bin"] for r in records]) if records else {}
    md = grouped_table(by, "Bin", order=range(4), names=dict(enumerate(BIN_LABELS)))
    return {BIN_LABELS[b]: by[b] for b in range(4) if b in by}, md


def viewpoint_gap_table(records: Sequence[Mapping]) -> tuple[dict, str]:
    """The appendix table: rows = axis, columns = angle, cells AR and ADD (percent); then
    the median rotation error with valid/pairs, and the false-valid poses per cell (valid
    but rotation error > :data:`FALSE_VALID_DEG`) with the failures by status.

    Returns ``(doc, markdown)``; ``doc = {"angles": [...], "axes": [...], "cells":
    {axis: {angle: summary}}, "false_valid": n, "failures_by_status": {...}}`` (each cell
    summary is :func:`summarize_records`'s: ``re_deg_median``, ``false_valid``,
    ``failures_by_status``, ...)."""
    keys = [(r["tag_axis"], float(r["tag_angle_deg"])) for r in records]
    by = summarize_records_by(records, keys) if records else {}
    axes = list(OrderedDict.fromkeys(k[0] for k in keys))
    angles = sorted({k[1] for k in keys})
    cells = {ax: {a: by[(ax, a)] for a in angles if (ax, a) in by} for ax in axes}

    def rows(cell, width):
        """One markdown row per axis: ``cell(summary)`` -> ``width`` strings per angle."""
        out = []
        for ax in axes:
            row = [ax.upper()]
            for a in angles:
                s = cells[ax].get(a)
                row += ["-"] * width if s is None else cell(s)
            out.append("| " + " | ".join(row) + " |")
        return out

    def median_cell(s):
        med = "-" if s["re_deg_median"] is None else f"{s['re_deg_median']:.1f}"
        return [f"{med} ({s['valid_count']}/{s['count']})"]

    def failure_cell(s):
        f = ", ".join(f"{n} {c}" for n, c in s["failures_by_status"].items() if c)
        return [f"{s['false_valid']}/{s['valid_count']}" + (f"; {f}" if f else "")]

    total = summarize_records(records)
    per_angle = "| Axis \\ alpha | " + " | ".join(f"{a:g}°" for a in angles) + " |"
    lines = ["| Axis \\ alpha | " + " | ".join(f"{a:g}° AR | {a:g}° ADD" for a in angles) + " |",
             "|---|" + "---|" * (2 * len(angles))]
    lines += rows(lambda s: [_pct(s["ar"]), _pct(s["add_0.1d"])], 2)
    lines += ["", "Median rotation error (deg, valid estimates) and valid/pairs:", "",
              per_angle, "|---|" + "---|" * len(angles)]
    lines += rows(median_cell, 1)
    lines += ["", f"False-valid poses (valid, rotation error > {FALSE_VALID_DEG:g}°) / valid, "
              f"and failures by status (overall: {total['false_valid']} false valid of "
              f"{total['valid_count']} valid, {total['failed']} failed of {total['count']}):",
              "", per_angle, "|---|" + "---|" * len(angles)]
    lines += rows(failure_cell, 1)
    if records and all("ceiling" in r for r in records):
        lines += ["", "Ceiling AR (the ground-truth rotation with the translation the corrupted "
                  f"depths imply; overall {_pct(total['ceiling']['ar'])}) and rotation recall "
                  "@15° of the estimates:", "", per_angle, "|---|" + "---|" * len(angles)]
        lines += rows(lambda s: [f"{_pct(s['ceiling']['ar'])} / "
                                 f"{_pct(s['rot_recall_15'])}"], 1)
    doc = {"angles": angles, "axes": axes,
           "cells": {ax: {f"{a:g}": c for a, c in cs.items()} for ax, cs in cells.items()},
           "false_valid": total["false_valid"],
           "failures_by_status": total["failures_by_status"]}
    return doc, "\n".join(lines)


# the weights named after the registration in its sentence (PointDSC's are named in it)
_WEIGHT_NAMES = {"depth": "depth", "scaler": "token scalers", "loftr": "LoFTR"}


def registration_line(setting: Mapping) -> str | None:
    """The sentence under the title of ``summary.md`` / ``sweep.md`` naming the registration
    a run used and the weights given, from the summary's ``setting`` (``registration``,
    ``verify`` and, when the run was given them, ``weights``: ``{"depth", "scaler",
    "loftr", "pointdsc"}``, the specs as given, ``None`` where unused). ``None`` for a
    setting without ``registration`` (a summary written before it was recorded)."""
    reg = setting.get("registration")
    if reg is None:
        return None
    verify, w = setting["verify"], setting.get("weights") or {}
    if reg == "pointdsc":
        named = f" (weights `{w['pointdsc']}`)" if w.get("pointdsc") is not None else ""
        line = f"Registration: PointDSC{named}, " + (
            "its refined pose and best seeds joining RANSAC's hypotheses in the dense "
            "verification." if verify else "its pose alone (no dense verification).")
    else:
        line = "Registration: RANSAC (weighted Procrustes)" + (
            ", then the dense verification." if verify else ", match-only (no dense "
            "verification).")
    given = [f"{_WEIGHT_NAMES[k]} `{v}`" for k, v in w.items()
             if v is not None and k in _WEIGHT_NAMES]
    return line + (" Weights: " + ", ".join(given) + "." if given else "")


def _titled(title: str, setting: Mapping) -> list[str]:
    """A markdown document's first lines: ``title``, then the :func:`registration_line` of
    ``setting`` when it has one."""
    line = registration_line(setting)
    return [title, ""] + ([line, ""] if line is not None else [])


def sweep_markdown(docs: Mapping[str, Mapping]) -> str:
    """``sweep.md`` of the ``depth-noise`` preset: one row per condition (``{name: summary
    document of run}``): the depth-error model, valid / false-valid / rejected by the dense
    check, AR, its ceiling and the gap, the rotation-only recalls and median error; under
    the title, the registration of the conditions' (one) ``setting``
    (:func:`registration_line`)."""
    first = next(iter(docs.values()), {})
    lines = _titled("# Depth-noise sweep", first.get("setting", {})) + [
        "Each condition corrupts the depth the pose stage sees "
        "(`singref6d_jax.data.depth_noise`); ceiling = the AR of the ground-truth rotation "
        "with the translation the corrupted depths imply. Recalls in percent.", "",
        "| condition | depth noise | pairs | valid | false valid | rejected_by_verification "
        "| AR | ceiling AR | AR - ceiling | rot. recall @5° / @15° / @30° | median rot. "
        "error (valid) |",
        "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, d in docs.items():
        s, c = d["overall"], d["counts"]
        ce = s.get("ceiling")
        med = s.get("re_sym_deg_median")
        lines.append("| " + " | ".join([
            name, f"`{d['depth_noise']}`" if d.get("depth_noise") else "exact",
            str(c["attempted"]), str(c["valid"]), str(c["false_valid"]),
            str(c["failures_by_status"].get("rejected_by_verification", 0)), _pct(s["ar"]),
            "100 (exact)" if ce is None else _pct(ce["ar"]),
            "-" if ce is None else f"{100 * (s['ar'] - ce['ar']):+.1f}",
            " / ".join(_pct(s.get(f"rot_recall_{a}", 0.0)) for a in (5, 15, 30)),
            "-" if med is None else f"{med:.2f}°"]) + " |")
    return "\n".join(lines) + "\n"


GAP_AXIS_PHRASES = {"world": "the world axis", "camera": "the reference camera axis",
                    "mixed": "the world or the reference camera axis (per pair)"}


def summary_markdown(doc: Mapping, viewpoint_gap_md: str | None = None,
                     gap_frame: str = "world") -> str:
    """``summary.md``: the summary document ``doc`` of
    :func:`~singref6d_jax.evaluate.loop.run` (``dataset``, ``preset``, ``seed``,
    ``setting``, ``counts`` with ``bop_csv_rows``, ``overall``, ``by_bin``, ``by_object``,
    ``object_names``) as markdown: the title, the setting's :func:`registration_line`, the
    counts line, :func:`summary_table`,
    :func:`failure_table`, the viewpoint-bin and per-object tables, then
    ``viewpoint_gap_md`` (:func:`viewpoint_gap_table`'s markdown) when given, headed by the
    rotation frame of its pairs: ``gap_frame`` ``"world"`` (the paper's set-up),
    ``"camera"`` (the reference camera's axes) or ``"mixed"``."""
    if gap_frame not in GAP_AXIS_PHRASES:
        raise ValueError(f"gap_frame: got {gap_frame!r}, expected one of "
                         f"{tuple(GAP_AXIS_PHRASES)}")
    counts, setting = doc["counts"], doc["setting"]
    preset = doc.get("preset")
    title = f"# Evaluation: {doc['dataset']}" + (f" (preset {preset})" if preset else "")
    md = _titled(title, setting) + [
        f"Pairs attempted {counts['attempted']}, valid {counts['valid']} (false valid: "
        f"{counts['false_valid']}, rotation error > {FALSE_VALID_DEG:g}°), failed "
        f"{counts['failed']} (failures count as incorrect); BOP CSV rows (valid only; "
        f"score = confidence) {counts['bop_csv_rows']}. Seed {doc['seed']}. Recalls in "
        "percent; ADD = ADD(S)-0.1d.", "",
        summary_table([(setting["matcher"], setting["depth"], doc["overall"])]), ""]
    noise = doc.get("depth_noise")
    if noise:
        md += [f"Depth the pose stage saw: the dataset's depth corrupted by `{noise}` "
               "(`singref6d_jax.data.depth_noise`; ground truth and the VSD test depth "
               "untouched). Ceiling: the ground-truth rotation with the translation those "
               "corrupted depths imply (what a perfect rigid registration reaches).", ""]
    md += ["## Rotation" + (" and ceiling" if doc["overall"].get("ceiling") else ""), "",
           rotation_table(doc["overall"]), "",
          "## Failures by status", "", failure_table(counts), "",
          "## By query-reference viewpoint (geodesic distance)", "",
          grouped_table(doc["by_bin"], "Bin", order=BIN_LABELS), "",
          "## By object", "",
          grouped_table(doc["by_object"], "Object", names=doc["object_names"]), ""]
    if viewpoint_gap_md is not None:
        md += [f"## Viewpoint gap (rotation of the query camera about "
               f"{GAP_AXIS_PHRASES[gap_frame]})", "", viewpoint_gap_md, ""]
    return "\n".join(md)


def _figure(figsize):
    """A matplotlib ``Figure`` on its own Agg canvas: no pyplot state, no backend switch (a
    notebook kernel's backend stays as it is)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def _curves(records: Sequence[Mapping]) -> dict:
    """Fine recall curves for plotting (fractions of pairs)."""
    diam = np.asarray([r["diameter"] for r in records], np.float64)
    th_rel = np.linspace(0.0, 0.5, 51)
    th_px = np.linspace(0.0, 50.0, 51)
    vsd = np.asarray([r["vsd"] for r in records], np.float64)          # [n, taus]
    return {
        "th_rel": th_rel, "th_px": th_px,
        "vsd": np.mean([recall(vsd[:, i], th_rel) for i in range(vsd.shape[1])], axis=0),
        "mssd": recall(np.asarray([r["mssd"] for r in records]) / diam, th_rel),
        "mspd": recall([r["mspd_640"] for r in records], th_px),
        "add": recall(np.asarray([r["add_0.1d"] for r in records]) / diam, th_rel),
    }


def plot_recall_curves(records: Sequence[Mapping], path: str, title: str = "") -> str:
    """Recall vs threshold for VSD (averaged over tau), MSSD and ADD(S) (x diameter) and
    MSPD (px at width 640); the BOP threshold ranges are shaded. Writes a PNG."""
    c = _curves(records)
    fig = _figure((15, 3.6))
    axs = fig.subplots(1, 4)
    spec = [("VSD", "th_rel", "vsd", "VSD error threshold", (0.05, 0.5)),
            ("MSSD", "th_rel", "mssd", "threshold (x diameter)", (0.05, 0.5)),
            ("MSPD", "th_px", "mspd", "threshold (px @ 640 wide)", (5, 50)),
            ("ADD(S)", "th_rel", "add", "threshold (x diameter)", (ADD_THRESHOLD,) * 2)]
    for ax, (name, x, y, xl, band) in zip(axs, spec):
        ax.plot(c[x], c[y], lw=2)
        if band[0] == band[1]:
            ax.axvline(band[0], color="grey", ls="--", lw=1)
        else:
            ax.axvspan(*band, color="grey", alpha=0.12)
        ax.set_title(name)
        ax.set_xlabel(xl)
        ax.set_ylim(0, 1.02)
        ax.grid(alpha=0.3)
    axs[0].set_ylabel("recall")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def plot_viewpoint_gap(doc: Mapping, path: str, title: str = "") -> str:
    """AR, ADD(S)-0.1d (percent), median rotation error (deg, valid estimates) and the
    valid / false-valid rates (percent of pairs; false valid = valid with a rotation error
    above :data:`FALSE_VALID_DEG`) vs the query-reference angle, one line per axis. Failed
    pairs have no error to plot: they lower the valid rate. Writes a PNG."""
    fig = _figure((17, 3.6))
    axs = fig.subplots(1, 4)
    for k, (ax_name, cells) in enumerate(doc["cells"].items()):
        a = sorted(float(v) for v in cells)
        s = [cells[f"{v:g}"] for v in a]
        c = f"C{k}"
        axs[0].plot(a, [100 * x["ar"] for x in s], "o-", color=c, label=ax_name.upper())
        axs[1].plot(a, [100 * x["add_0.1d"] for x in s], "o-", color=c, label=ax_name.upper())
        axs[2].plot(a, [np.nan if x["re_deg_median"] is None else x["re_deg_median"]
                        for x in s], "o-", color=c, label=ax_name.upper())
        axs[3].plot(a, [100 * x["valid_count"] / max(x["count"], 1) for x in s], "o-",
                    color=c, label=f"{ax_name.upper()} valid")
        axs[3].plot(a, [100 * x.get("false_valid", 0) / max(x["count"], 1) for x in s], "x--",
                    color=c, label=f"{ax_name.upper()} false valid")
    for ax, yl in zip(axs, ("AR (%)", "ADD(S)-0.1d (%)", "median rotation error (deg)",
                            "pairs (%)")):
        ax.set_xlabel("query-reference rotation (deg)")
        ax.set_ylabel(yl)
        ax.grid(alpha=0.3)
        ax.legend(title="axis", fontsize=7)
    axs[3].set_title(f"valid / false valid (> {FALSE_VALID_DEG:g}° rotation error)",
                     fontsize=9)
    for ax in (axs[0], axs[1], axs[3]):
        ax.set_ylim(0, 102)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path
