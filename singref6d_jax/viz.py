"""Figures (matplotlib, Agg backend): depth maps, match lines, projected 3-D boxes.

Host-side helpers; inputs are NumPy (or JAX) arrays in the package conventions
(RGB uint8 ``[H, W, 3]``, depth metres, ``(u, v)`` pixels, ``T_m2c`` 4x4, ``K`` 3x3).
Drawing functions take a matplotlib ``Axes`` (works inline in notebooks); the ``save_*`` /
``*_figure`` functions build a standalone ``Figure`` (no pyplot, no display needed).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib
import numpy as np
from matplotlib.figure import Figure

__all__ = ["box_corners", "project_box", "show_depth", "draw_matches", "mark_invalid",
           "pose_figure", "save_depth_png"]

# edges of the 8 corners produced by box_corners (binary order x, y, z)
_EDGES = [(0, 1), (0, 2), (1, 3), (2, 3), (4, 5), (4, 6), (5, 7), (6, 7),
          (0, 4), (1, 5), (2, 6), (3, 7)]


def box_corners(bounds: np.ndarray) -> np.ndarray:
    """``[8, 3]`` corners of an axis-aligned box ``bounds = [[xmin, ymin, zmin], [xmax, ...]]``
    (object frame, metres)."""
    b = np.asarray(bounds, np.float64)
    return np.array([[b[i, 0], b[j, 1], b[k, 2]] for i in (0, 1) for j in (0, 1) for k in (0, 1)])


def _project(pts_obj, T, K):
    T = np.asarray(T, np.float64)
    K = np.asarray(K, np.float64)
    p = pts_obj @ T[:3, :3].T + T[:3, 3]
    z = np.maximum(p[:, 2:3], 1e-9)
    return (p @ K.T)[:, :2] / z


def project_box(ax, bounds, T, K, color="lime", label=None, lw=1.5):
    """Draw the projected 3-D bounding box of an object at pose ``T`` on ``ax``."""
    uv = _project(box_corners(bounds), T, K)
    for n, (i, j) in enumerate(_EDGES):
        ax.plot(uv[[i, j], 0], uv[[i, j], 1], color=color, lw=lw,
                label=label if n == 0 else None)


def show_depth(ax, depth, title="depth", vmin=None, vmax=None, cmap="turbo"):
    """Depth colour map with a colour bar in metres (the scale bar). Invalid (0) pixels are
    shown black."""
    d = np.asarray(depth, np.float64)
    valid = (d > 0) & np.isfinite(d)
    if vmin is None:
        vmin = float(d[valid].min()) if valid.any() else 0.0
    if vmax is None:
        vmax = float(d[valid].max()) if valid.any() else 1.0
    cm = matplotlib.colormaps[cmap].with_extremes(bad="black")
    im = ax.imshow(np.where(valid, d, np.nan), cmap=cm, vmin=vmin, vmax=vmax)
    cb = ax.figure.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
    cb.set_label("metres")
    ax.set_title(title)
    ax.axis("off")
    return im


def save_depth_png(path, depth, title="depth"):
    """Write a depth colour map with its scale bar to ``path``."""
    fig = Figure(figsize=(6, 4.5))
    show_depth(fig.add_subplot(1, 1, 1), depth, title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)


def draw_matches(ax, img0, img1, kpts0, kpts1, valid, inliers=None, max_lines=300, title=None):
    """Side-by-side images with match lines: inliers green, outliers red (all blue when
    ``inliers`` is None). Only ``valid`` slots are drawn (at most ``max_lines``)."""
    img0, img1 = np.asarray(img0), np.asarray(img1)
    h = max(img0.shape[0], img1.shape[0])
    canvas = np.zeros((h, img0.shape[1] + img1.shape[1], 3), np.uint8)
    canvas[: img0.shape[0], : img0.shape[1]] = img0
    canvas[: img1.shape[0], img0.shape[1]:] = img1
    ax.imshow(canvas)
    v = np.asarray(valid, bool)
    idx = np.nonzero(v)[0][:max_lines]
    k0, k1 = np.asarray(kpts0), np.asarray(kpts1)
    inl = None if inliers is None else np.asarray(inliers, bool)
    for i in idx:
        c = "tab:blue" if inl is None else ("lime" if inl[i] else "red")
        ax.plot([k0[i, 0], k1[i, 0] + img0.shape[1]], [k0[i, 1], k1[i, 1]], color=c, lw=0.6,
                alpha=0.8)
    n_in = "" if inl is None else f", {int(inl[v].sum())} inliers (green) / outliers (red)"
    ax.set_title(title or f"{int(v.sum())} matches{n_in}")
    ax.axis("off")


def mark_invalid(ax, status: str, where: str = "upper left"):
    """Label ``ax`` with ``"invalid: <status>"`` (a red box) for a pair with no pose: its
    placeholder pose is never drawn and no error is shown."""
    x, ha = (0.02, "left") if "left" in where else (0.98, "right")
    y, va = (0.98, "top") if "upper" in where else (0.02, "bottom")
    ax.text(x, y, f"invalid: {status}\n(no pose estimated)", transform=ax.transAxes,
            ha=ha, va=va, color="white", fontsize=9, fontweight="bold",
            bbox=dict(facecolor="red", alpha=0.8, edgecolor="none", pad=3))


def pose_figure(path, query_rgb, ref_rgb, kpts0, kpts1, valid, inliers, bounds, K_query,
                T_gt, T_est, depth_query=None, title=None, *, status: str = "ok",
                confidence=None):
    """The demo figure: matches (top), query with ground-truth (green) vs estimated
    (magenta) projected 3-D boxes, and optionally the query depth map. Saved to ``path``.

    ``status`` is the pair's :mod:`singref6d_jax.status` name: for anything but ``"ok"``
    (or ``T_est=None``) no estimated box is drawn and the query panel is labelled
    ``"invalid: <status>"`` (:func:`mark_invalid`); ``T_gt`` may be ``None`` (no ground
    truth to draw). ``confidence`` (optional, in [0, 1]) is shown for a valid pose.
    """
    ok = status == "ok" and T_est is not None
    ncols = 3 if depth_query is not None else 2
    fig = Figure(figsize=(5 * ncols, 8))
    ax0 = fig.add_subplot(2, 1, 1)
    draw_matches(ax0, query_rgb, ref_rgb, kpts0, kpts1, valid, inliers)
    ax1 = fig.add_subplot(2, ncols, ncols + 1)
    ax1.imshow(np.asarray(query_rgb))
    if T_gt is not None:
        project_box(ax1, bounds, T_gt, K_query, color="lime", label="ground truth")
    if ok:
        project_box(ax1, bounds, T_est, K_query, color="magenta", label="estimate", lw=1.0)
    else:
        mark_invalid(ax1, status if status != "ok" else "no estimate")
    if ax1.get_legend_handles_labels()[0]:
        ax1.legend(loc="lower right", fontsize=8)
    conf = f", confidence {float(confidence):.2f}" if ok and confidence is not None else ""
    ax1.set_title("query: projected 3-D boxes" + conf)
    ax1.axis("off")
    ax2 = fig.add_subplot(2, ncols, ncols + 2)
    ax2.imshow(np.asarray(ref_rgb))
    ax2.set_title("reference")
    ax2.axis("off")
    if depth_query is not None:
        show_depth(fig.add_subplot(2, ncols, ncols + 3), depth_query, "query depth")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    return fig
