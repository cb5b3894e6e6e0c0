"""PNG figures of an evaluation: IoU bars, precision/recall against tau, top-down mesh views."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from jointfusion_ros.evaluation.metrics import MeshDistances


def pyplot():  # noqa: ANN201
    """matplotlib.pyplot on the file-only Agg backend (these machines have no screen)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_iou_bars(names: tuple[str, ...], iou: tuple[float | None, ...], path: Path,
                  upper: tuple[float | None, ...] | None = None, colors: np.ndarray | None = None) -> None:
    """Per-class IoU bars (classes present in the ground truth), the upper bound beside them."""
    plt = pyplot()
    keep = [i for i, v in enumerate(iou) if v is not None or (upper is not None and upper[i] is not None)]
    x = np.arange(len(keep))
    fig, ax = plt.subplots(figsize=(max(6, 0.5 * len(keep) + 2), 3.8))
    width = 0.4 if upper is not None else 0.7
    pred = [iou[i] or 0.0 for i in keep]
    bar_colors = None if colors is None else [tuple(colors[i] / 255.0) for i in keep]
    ax.bar(x - (width / 2 if upper is not None else 0), pred, width, color=bar_colors, edgecolor="black",
           label="prediction")
    if upper is not None:
        ax.bar(x + width / 2, [upper[i] or 0.0 for i in keep], width, color="lightgray", edgecolor="black",
               hatch="//", label="upper bound (GT 2D labels)")
        ax.legend(fontsize=8)
    ax.set_xticks(x, [names[i] for i in keep], rotation=45, ha="right", fontsize=8)
    ax.set_ylabel("IoU (%)")
    ax.set_ylim(0, 100)
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_precision_recall(d: MeshDistances, path: Path, max_tau_m: float = 0.1) -> None:
    """Precision, recall and F-score against the threshold tau."""
    plt = pyplot()
    taus = np.linspace(0.0025, max_tau_m, 80)
    p = np.array([100 * np.mean(d.d_pred < t) for t in taus]) if len(d.d_pred) else np.zeros_like(taus)
    r = np.array([100 * np.mean(d.d_gt < t) for t in taus])
    with np.errstate(invalid="ignore", divide="ignore"):
        f = np.where(p + r > 0, 2 * p * r / (p + r), 0.0)
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for y, name in ((p, "precision"), (r, "recall"), (f, "F-score")):
        ax.plot(taus * 100, y, label=name)
    for t in (1, 2, 5):
        ax.axvline(t, color="gray", lw=0.6, ls=":")
    ax.set_xlabel("tau (cm)")
    ax.set_ylabel("percent")
    ax.set_ylim(0, 100)
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_topdown(points: np.ndarray, error_m: np.ndarray, labels: np.ndarray, palette: np.ndarray, path: Path,
                 max_error_m: float = 0.05, ceiling_cut_m: float = 0.3) -> None:
    """Top-down views of the predicted surface: coloured by distance to the ground truth, and by
    label. Points within `ceiling_cut_m` of the highest point are left out to show the inside."""
    plt = pyplot()
    if len(points) == 0:
        return
    keep = points[:, 2] < points[:, 2].max() - ceiling_cut_m
    pts, err, lab = points[keep], error_m[keep], labels[keep]
    order = np.argsort(pts[:, 2])  # higher surfaces drawn last (on top)
    pts, err, lab = pts[order], err[order], lab[order]
    fig, axes = plt.subplots(1, 2, figsize=(12, 5.5))
    sc = axes[0].scatter(pts[:, 0], pts[:, 1], c=np.minimum(err, max_error_m) * 100, s=0.3, cmap="turbo",
                         vmin=0, vmax=max_error_m * 100)
    fig.colorbar(sc, ax=axes[0], label="distance to ground truth (cm)")
    axes[0].set_title("error")
    axes[1].scatter(pts[:, 0], pts[:, 1], c=palette[np.clip(lab, 0, len(palette) - 1)] / 255.0, s=0.3)
    axes[1].set_title("labels")
    for ax in axes:
        ax.set_aspect("equal")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
