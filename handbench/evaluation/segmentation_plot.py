"""The hand-part segmentation picture of the ResPEL paper's Fig. 5 (matplotlib, imported lazily).

ResPEL's importance term G (N points x J pose dimensions) segments the hand without any
segmentation label: each point takes the hand part of the joint it votes for most
(``argmax_j G_nj``), and points that matter for no joint are background
(:meth:`handbench.estimators.respel.ResPEL.segment`). This module draws that: one panel per frame,
the points in the normalised frame seen from the camera (x right, y down), coloured by part with
:data:`handbench.core.joints.PART_COLORS` and grey for background, drawn far to near so that
the near surface is on top; optionally the ground-truth and predicted skeletons on top.
"""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from handbench.core.joints import PART_COLORS, PARTS, get_layout
from handbench.errors import HandbenchError
from handbench.evaluation.plots import new_figure, save_figure


def part_colors(parts: np.ndarray) -> np.ndarray:
    """RGB colours in [0, 1] for part ids (indices into :data:`PARTS`; -1 is background).

    Args:
        parts: (...,) int part ids.

    Returns:
        (..., 3) float colours.
    """
    table = np.array(
        [PART_COLORS[p] for p in PARTS] + [PART_COLORS["background"]], dtype=np.float64
    )
    parts = np.asarray(parts, dtype=np.int64)
    if parts.size and (parts.min() < -1 or parts.max() >= len(PARTS)):
        raise HandbenchError(f"part ids must be -1 (background) or 0..{len(PARTS) - 1}")
    return table[np.where(parts < 0, len(PARTS), parts)] / 255.0


def part_fractions(parts: np.ndarray) -> dict[str, float]:
    """Fraction of points per part (and ``background``) over all frames, in :data:`PARTS` order."""
    parts = np.asarray(parts, dtype=np.int64).reshape(-1)
    total = max(parts.size, 1)
    out = {p: float(np.count_nonzero(parts == k)) / total for k, p in enumerate(PARTS)}
    out["background"] = float(np.count_nonzero(parts < 0)) / total
    return out


def plot_segmentation(
    points_norm: np.ndarray,
    parts: np.ndarray,
    path,
    *,
    joints_norm: np.ndarray | None = None,
    gt_joints_norm: np.ndarray | None = None,
    layout: str | None = None,
    titles: Sequence[str] | None = None,
    title: str | None = None,
    caption: str | None = None,
    point_size: float = 4.0,
) -> Path:
    """Draw segmented point clouds, one panel per frame (the paper's Fig. 5).

    Args:
        points_norm: (K, N, 3) points of K frames in the normalised frame.
        parts: (K, N) part id per point (-1 background), e.g. ``ResPEL.segment(points)``.
        path: PNG to write (atomically).
        joints_norm: optional (K, J, 3) predicted joints (normalised frame), drawn as a dashed
            skeleton.
        gt_joints_norm: optional (K, J, 3) ground-truth joints, drawn as a solid skeleton.
        layout: the joint layout of the skeletons (its bones are drawn).
        titles: one title per panel (e.g. the frame ids).
        title: the figure's title.
        caption: text under the legend (what the picture shows, how to read it).
        point_size: marker area in points^2.

    Returns:
        ``path``.
    """
    points_norm = np.asarray(points_norm, dtype=np.float64)
    parts = np.asarray(parts)
    if points_norm.ndim != 3 or points_norm.shape[-1] != 3 or parts.shape != points_norm.shape[:2]:
        raise HandbenchError(
            f"points {points_norm.shape} and parts {parts.shape} must be (K, N, 3) and (K, N)"
        )
    count = points_norm.shape[0]
    if count == 0:
        raise HandbenchError("no frames to draw")
    bones = get_layout(layout).bones if layout else ()
    skeletons = [
        (np.asarray(j, dtype=np.float64), style)
        for j, style in ((gt_joints_norm, _GT_STYLE), (joints_norm, _PRED_STYLE))
        if j is not None
    ]
    cols = min(count, 4)
    rows = -(-count // cols)
    fig = new_figure(3.0 * cols, 3.0 * rows + 0.6)
    colors = part_colors(parts)
    # One square extent for every panel, so hand sizes compare across frames.
    xy = points_norm[..., :2]
    finite = np.isfinite(xy).all(axis=-1)
    half = float(np.abs(xy[finite]).max()) * 1.05 if finite.any() else 1.0
    for k in range(count):
        ax = fig.add_subplot(rows, cols, k + 1)
        pts = points_norm[k]
        keep = np.isfinite(pts).all(axis=1)
        order = np.argsort(-pts[keep, 2], kind="stable")  # far first: near points drawn on top
        sel = np.flatnonzero(keep)[order]
        ax.scatter(pts[sel, 0], pts[sel, 1], s=point_size, c=colors[k][sel], linewidths=0)
        for joints, style in skeletons:
            jts = joints[k]
            for a, b in bones:
                ax.plot(jts[[a, b], 0], jts[[a, b], 1], **style)
            ax.scatter(jts[:, 0], jts[:, 1], s=6, c=style["color"], linewidths=0)
        ax.set_xlim(-half, half)
        ax.set_ylim(half, -half)  # y down, as the camera sees it
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        if titles is not None:
            ax.set_title(str(titles[k]), fontsize="small")
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    handles = [Patch(color=np.array(PART_COLORS[p]) / 255.0, label=p) for p in PARTS]
    handles.append(Patch(color=np.array(PART_COLORS["background"]) / 255.0, label="background"))
    if gt_joints_norm is not None:
        handles.append(Line2D([], [], label="ground truth", **_GT_STYLE))
    if joints_norm is not None:
        handles.append(Line2D([], [], label="prediction", **_PRED_STYLE))
    fig.subplots_adjust(bottom=0.02, top=0.84 if rows == 1 else 0.92, wspace=0.05, hspace=0.15)
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.0),
               ncol=min(len(handles), 5), fontsize="small", frameon=False)  # fmt: skip
    chars = int(16 * fig.get_figwidth())  # about this many small-font characters per line
    if caption:
        text = textwrap.fill(caption, chars)
        # Under the legend's two rows: half an inch below the figure's bottom edge.
        fig.text(0.5, -0.5 / fig.get_figheight(), text, ha="center", va="top", fontsize="small")
    if title:
        fig.suptitle(textwrap.fill(title, int(0.6 * chars)), fontsize="medium")
    return save_figure(fig, Path(path))


#: Skeleton styles: the ground truth solid black, the prediction dashed magenta.
_GT_STYLE = {"color": "black", "linewidth": 1.0, "alpha": 0.9, "linestyle": "-"}
_PRED_STYLE = {"color": "#d01c8b", "linewidth": 1.0, "alpha": 0.9, "linestyle": "--"}


__all__ = ["part_colors", "part_fractions", "plot_segmentation"]
