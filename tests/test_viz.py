"""Figures (singref6d_jax.viz): an invalid pose is labelled and never drawn."""
import numpy as np

from singref6d_jax import viz
from singref6d_jax.data.synthetic import default_intrinsics, look_at_pose

HW = (96, 128)


def _args():
    rgb = np.full(HW + (3,), 128, np.uint8)
    k = np.array([[10.0, 10.0], [20.0, 30.0]], np.float32)
    bounds = np.array([[-0.03, -0.03, -0.03], [0.03, 0.03, 0.03]])
    T = look_at_pose(0.45, 30.0, 35.0, 0.0)
    return rgb, k, bounds, default_intrinsics(HW), T


def _query_axes(fig):
    return [a for a in fig.axes if a.get_title().startswith("query: projected")][0]


def test_pose_figure_valid_draws_both_boxes(tmp_path):
    rgb, k, bounds, K, T = _args()
    fig = viz.pose_figure(tmp_path / "ok.png", rgb, rgb, k, k, np.ones(2, bool),
                          np.ones(2, bool), bounds, K, T, T, title="x", confidence=0.8)
    ax = _query_axes(fig)
    assert len(ax.lines) == 24                              # ground truth + estimate boxes
    assert "confidence 0.80" in ax.get_title()
    assert not any("invalid" in t.get_text() for t in ax.texts)


def test_pose_figure_invalid_is_marked_not_drawn(tmp_path):
    rgb, k, bounds, K, T = _args()
    fig = viz.pose_figure(tmp_path / "bad.png", rgb, rgb, k, k, np.ones(2, bool),
                          np.zeros(2, bool), bounds, K, T, T, status="too_few_matches",
                          confidence=0.0)
    ax = _query_axes(fig)
    assert len(ax.lines) == 12                              # the ground truth box only
    assert [lb for lb in ax.get_legend_handles_labels()[1]] == ["ground truth"]
    assert any("invalid: too_few_matches" in t.get_text() for t in ax.texts)
    assert "confidence" not in ax.get_title()
    assert (tmp_path / "bad.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # no estimate at all (T_est=None), no ground truth: still labelled, nothing drawn
    fig = viz.pose_figure(tmp_path / "none.png", rgb, rgb, k, k, np.ones(2, bool), None,
                          bounds, K, None, None, status="empty_mask")
    ax = _query_axes(fig)
    assert len(ax.lines) == 0 and any("invalid: empty_mask" in t.get_text() for t in ax.texts)
