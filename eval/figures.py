"""Figures in the label set's palette (the paper's for nuScenes): a bird's-eye view of labels beside each
run's prediction, and the per-class IoU as grouped bars. PNG via matplotlib's Agg canvas (no display,
no global pyplot state); matplotlib is imported only when a figure is drawn."""

from __future__ import annotations

from pathlib import Path
from typing import Dict, Optional, Sequence

import numpy as np

from tacocc.io import atomic_path
from tacocc.labelsets import EMPTY, IGNORE, NUSCENES, LabelSet

from .evaluate import RunResult


def bev_labels(labels: np.ndarray) -> np.ndarray:
    """(X, Y, Z) labels -> (X, Y) the label of the highest non-free voxel of each column (0 when the
    column is free). Ignored voxels (255) count as non-free, so they show where the labels are unknown."""
    labels = np.asarray(labels)
    if labels.ndim != 3:
        raise ValueError(f"labels must be (X, Y, Z), got shape {labels.shape}")
    occupied = labels != EMPTY
    top = labels.shape[2] - 1 - np.argmax(occupied[:, :, ::-1], axis=2)
    bev = np.take_along_axis(labels, top[:, :, None], axis=2)[:, :, 0]
    return np.where(occupied.any(axis=2), bev, EMPTY).astype(labels.dtype)


def palette_lut(labelset: LabelSet = NUSCENES) -> np.ndarray:
    """(256, 3) uint8: row i is the colour of label i; 255 (ignore) black, unused rows magenta-grey."""
    lut = np.full((256, 3), (128, 0, 128), dtype=np.uint8)
    lut[: labelset.num_classes] = np.asarray(labelset.palette, dtype=np.uint8)
    lut[IGNORE] = 0
    return lut


def bev_image(labels: np.ndarray, labelset: LabelSet = NUSCENES) -> np.ndarray:
    """(X, Y, Z) labels -> (Y, X, 3) uint8 RGB, drawn as seen from above in the lidar frame:
    x to the right, y up (nuScenes: y forward; KITTI: x forward, y left)."""
    return palette_lut(labelset)[bev_labels(labels).T[::-1]]


def _figure(width_in: float, height_in: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", bbox_inches="tight")
    return Path(path)


def _legend_handles(labelset: LabelSet):
    from matplotlib.patches import Patch

    return [
        Patch(facecolor=np.asarray(labelset.palette[i + 1]) / 255.0, edgecolor="0.5", label=name)
        for i, name in enumerate(labelset.semantic_classes)
    ] + [Patch(facecolor="black", label="ignore (255)")]


def save_bev(
    path: Path,
    token: str,
    gt: np.ndarray,
    predictions: Dict[str, Optional[np.ndarray]],
    extent: Optional[Sequence[float]] = None,
    labelset: LabelSet = NUSCENES,
) -> Path:
    """One row of panels: the labels, then each run's prediction (a blank panel when it has none).
    ``extent``: (x_min, x_max, y_min, y_max) in metres for the axes."""
    panels = [("labels", gt)] + list(predictions.items())
    fig = _figure(3.2 * len(panels) + 2.2, 3.6)
    for i, (name, vol) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1)
        if vol is None:
            ax.text(0.5, 0.5, "no prediction", ha="center", va="center", transform=ax.transAxes)
            ax.set_xticks([])
            ax.set_yticks([])
        else:
            ax.imshow(bev_image(vol, labelset), extent=extent, interpolation="nearest")
            if extent is not None:
                ax.set_xlabel("x (m)")
                if i == 0:
                    ax.set_ylabel("y (m)")
        ax.set_title(name, fontsize=9)
    fig.legend(handles=_legend_handles(labelset), loc="center right", fontsize=6, frameon=False)
    fig.suptitle(f"sample {token} (bird's-eye view, highest occupied voxel)", fontsize=9)
    return _save(fig, path)


def unscored_columns(labels: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(X, Y) bool: the columns where what a bird's-eye view shows is outside ``mask`` (X, Y, Z): the
    highest occupied voxel, or, for a free column, every voxel of it."""
    labels = np.asarray(labels)
    occupied = labels != EMPTY
    top = labels.shape[2] - 1 - np.argmax(occupied[:, :, ::-1], axis=2)
    top_seen = np.take_along_axis(mask, top[:, :, None], axis=2)[:, :, 0]
    return ~np.where(occupied.any(axis=2), top_seen, mask.any(axis=2))


def masked_bev_image(
    labels: np.ndarray, mask: Optional[np.ndarray], labelset: LabelSet, shade: float = 0.45
) -> np.ndarray:
    """(X, Y, Z) labels -> (Y, X, 3) uint8 RGB seen from above (as `bev_image`), darkened by ``shade`` in
    the columns the evaluation does not score (`unscored_columns`)."""
    rgb = bev_image(labels, labelset).astype(np.float64)
    if mask is not None:
        rgb[unscored_columns(labels, mask).T[::-1]] *= 1.0 - shade
    return rgb.round().astype(np.uint8)


def save_masked_bev(
    path: Path,
    token: str,
    labels: np.ndarray,
    mask: Optional[np.ndarray],
    predictions: Dict[str, Optional[np.ndarray]],
    extent: Optional[Sequence[float]] = None,
    labelset: LabelSet = NUSCENES,
    mask_name: str = "camera",
) -> Path:
    """Labels and each run's prediction from above over every voxel, darkened and hatched where the
    evaluation's ``mask`` (X, Y, Z) bool leaves them out, then the share of each column inside the mask."""
    panels = [("labels", labels)] + list(predictions.items())
    n = len(panels) + (mask is not None)
    fig = _figure(3.4 * n + 0.6, 3.8)
    for i, (name, vol) in enumerate(panels):
        ax = fig.add_subplot(1, n, i + 1)
        if vol is None:
            ax.text(0.5, 0.5, "no prediction", ha="center", va="center", transform=ax.transAxes)
            ax.set_xticks([])
            ax.set_yticks([])
        else:
            ax.imshow(masked_bev_image(vol, mask, labelset), extent=extent, interpolation="nearest")
            if mask is not None:
                hidden = unscored_columns(vol, mask).T.astype(np.float64)  # (Y, X), y ascending
                lo = extent or (0, hidden.shape[1], 0, hidden.shape[0])
                xs = np.linspace(lo[0], lo[1], hidden.shape[1] + 1)
                ys = np.linspace(lo[2], lo[3], hidden.shape[0] + 1)
                ax.contourf(
                    0.5 * (xs[1:] + xs[:-1]),
                    0.5 * (ys[1:] + ys[:-1]),
                    hidden,
                    levels=[0.5, 1.5],
                    colors="none",
                    hatches=["////"],
                )
            if extent is not None:
                ax.set_xlabel("x (m)")
                if i == 0:
                    ax.set_ylabel("y (m)")
        ax.set_title(name, fontsize=9)
    if mask is not None:
        ax = fig.add_subplot(1, n, n)
        im = ax.imshow(
            mask.mean(axis=2).T[::-1], extent=extent, cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest"
        )
        ax.set_title(f"{mask_name} mask: share of each column", fontsize=9)
        if extent is not None:
            ax.set_xlabel("x (m)")
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
    from matplotlib.patches import Patch

    handles = [
        Patch(facecolor=np.asarray(labelset.palette[i + 1]) / 255.0, edgecolor="0.5", label=name)
        for i, name in enumerate(labelset.semantic_classes)
    ]
    if mask is not None:
        handles.append(Patch(facecolor="white", edgecolor="0.3", hatch="////", label="not scored"))
    fig.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, 0.02), ncol=10, fontsize=6, frameon=False)
    where = f"darkened and hatched: outside the {mask_name} mask" if mask is not None else "every voxel scored"
    fig.suptitle(f"sample {token} (bird's-eye view, highest occupied voxel; {where})", fontsize=9)
    return _save(fig, path)


def save_class_iou_bars(
    path: Path,
    results: Sequence[RunResult],
    paper_row: Optional[Dict[str, float]] = None,
    paper_name: str = "paper",
    labelset: LabelSet = NUSCENES,
) -> Path:
    """Grouped bars of IoU (%) per class in the paper's column order, one bar per run (and the paper's
    row when given); each class's bars are filled with its palette colour, runs told apart by hatching."""
    names, order = labelset.table_order, [i - 1 for i in labelset.table_indices]
    series = [(r.name, 100.0 * r.scores().class_iou[order]) for r in results]
    if paper_row is not None:
        series.append((paper_name, np.asarray([paper_row.get(c, np.nan) for c in names], dtype=np.float64)))
    n, width = len(series), 0.8 / len(series)
    hatches = ["", "//", "..", "xx", "\\\\", "--", "++", "oo"]
    colors = np.asarray([labelset.palette[i] for i in labelset.table_indices], dtype=np.float64) / 255.0
    fig = _figure(12, 4)
    ax = fig.add_subplot(1, 1, 1)
    x = np.arange(len(names))
    for j, (name, values) in enumerate(series):
        ax.bar(
            x - 0.4 + width * (j + 0.5),
            np.nan_to_num(values),
            width,
            color=colors,
            edgecolor="0.3",
            linewidth=0.5,
            hatch=hatches[j % len(hatches)],
            label=name,
        )
    ax.set_xticks(x)
    ax.set_xticklabels(names, rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("IoU (%)")
    ax.set_title("Per-class IoU", loc="left")
    if n > 1:
        legend = ax.legend(fontsize=8, ncol=n, loc="lower right", bbox_to_anchor=(1.0, 1.0), frameon=False)
        for handle in legend.legend_handles if hasattr(legend, "legend_handles") else legend.legendHandles:
            handle.set_facecolor("white")
    return _save(fig, path)
