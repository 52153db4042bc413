"""The comparison study's own pictures: the semantic map in 3D and the pipeline's steps side by side.

Why apart from ``reporting``: those pictures are shared by the demo and the benchmark; these two need
the benchmark's in-memory records (renderings, clusters, pseudo-labels of every method).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from scim_ros.data import classes
from scim_ros.data.atomic import atomic_save_figure
from scim_ros.experiments import reporting as ex


def world_up(poses: Sequence[np.ndarray]) -> np.ndarray:
    """Up direction of the world from camera poses (optical frame: y points down)."""
    down = np.mean([np.asarray(p)[:3, 1] for p in poses], axis=0)
    n = np.linalg.norm(down)
    return -down / n if n > 0 else np.array([0.0, 0.0, 1.0])


def map_picture(surface: Any, up: np.ndarray, path: Path, max_points: int = 25000, seed: int = 0) -> Path:
    """The semantic map in 3D: voxels coloured by class and by mean uncertainty (ceiling left out)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = np.asarray(surface.points, np.float64)
    lab = np.asarray(surface.labels)
    unc = np.asarray(surface.uncertainty, np.float64)
    keep = lab != 22  # ceiling hides the room
    idx = np.flatnonzero(keep)
    if idx.size > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(idx, max_points, replace=False))
    pts, lab, unc = pts[idx], lab[idx], unc[idx]
    # rotate so that "up" is z
    z = up / np.linalg.norm(up)
    x = np.cross(z, [1.0, 0, 0]) if abs(z[0]) < 0.9 else np.cross(z, [0, 1.0, 0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    P = (pts - pts.mean(0)) @ np.stack([x, y, z], 1)
    fig = plt.figure(figsize=(11, 5))
    for k, (title, colours) in enumerate((
            ("map: class", classes.palette()[np.clip(lab, 0, 255)] / 255.0),
            ("map: uncertainty (brighter = more uncertain)", None))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        if colours is None:
            ok = np.isfinite(unc)
            lo, hi = (np.percentile(unc[ok], [2, 98]) if ok.any() else (0.0, 1.0))
            sc = ax.scatter(P[:, 0], P[:, 1], P[:, 2], c=np.where(ok, unc, lo), cmap="magma", vmin=lo, vmax=hi,
                            s=0.5, linewidths=0)
            fig.colorbar(sc, ax=ax, shrink=0.6)
        else:
            ax.scatter(P[:, 0], P[:, 1], P[:, 2], c=colours, s=0.5, linewidths=0)
        ax.set_title(title, fontsize=9)
        ax.view_init(elev=55, azim=-60)
        ax.set_axis_off()
    fig.tight_layout()
    return atomic_save_figure(fig, path, dpi=100)


def pipeline_picture(path: Path, records: Sequence[Any], gts: Sequence[np.ndarray], clusters: Sequence[np.ndarray],
                     pseudolabels: Sequence[np.ndarray], n_frames: int = 3,
                     extra: dict[str, Sequence[np.ndarray]] | None = None) -> Path:
    """Training trajectory: rgb / ground truth / base prediction / rendered map / rendered uncertainty /
    SCIM clusters / SCIM pseudo-labels (then ``extra``: title -> label images per record), a few frames."""
    picks = np.unique(np.linspace(0, len(records) - 1, n_frames).round().astype(int))
    rows = []
    for i in picks:
        r = records[i]
        rows.append([r.color, ex.colorize(gts[i]), ex.colorize(r.pred_labels), ex.colorize(r.rendering.labels),
                     ex.heat(r.rendering.uncertainty), ex.colorize(ex.cluster_ids(clusters[i])),
                     ex.colorize(pseudolabels[i]), *[ex.colorize(imgs[i]) for imgs in (extra or {}).values()]])
    titles = ["rgb", "ground truth", "base prediction", "rendered map", "rendered uncertainty", "SCIM clusters",
              "SCIM pseudo-labels", *(extra or {})]
    return ex.save_png(path, ex.side_by_side(rows, titles))
