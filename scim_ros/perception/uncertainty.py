"""Paper step 1: per-pixel uncertainty from segmentation logits.

The paper uses the max logit with the post-processing of Standardized Max Logits (SML, Jung et
al. 2021, code ``shjung13/Standardized-max-logits``, ``network/deepv3.py``) but WITHOUT the
standardisation step:

1. boundary suppression: boundaries of the predicted label map (dilation with a 3x3 cross !=
   erosion with a 3x3 square) are expanded by binary dilation with L1-ball kernels of radius
   ``boundary_width - i - 1`` (i = iteration, radius 0 in the last iteration); in each iteration
   the values on the expanded boundary are replaced by the mean of the non-boundary values in
   their 3x3 neighbourhood (replication padding), propagating confident interior values inwards;
2. dilated smoothing: a normalised 7x7 Gaussian (sigma 1) convolved with dilation 6
   (replication padding).

Uncertainty = minus the post-processed max logit (higher = more uncertain). A pixel is confident
when ``uncertainty < delta`` (paper: delta = -3 on its networks; ours is calibrated per model and
stored in ``meta["uncertainty"]["delta"]``). Softmax entropy is available as an alternative.

Everything is torch, vectorised over the batch, on the logits' device.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

METHODS: tuple[str, ...] = ("sml", "maxlogit", "entropy")
SML_DEFAULTS: dict[str, Any] = {"boundary_width": 4, "boundary_iteration": 4, "kernel_size": 7, "dilation": 6,
                                "sigma": 1.0}


def check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueError(f"uncertainty method {method!r} unknown; choose one of {METHODS}")


def l1_ball_kernel(radius: int, device: str | torch.device = "cpu") -> torch.Tensor:
    """``(2r+1) x (2r+1)`` float kernel, 1 where ``|dy| + |dx| <= r`` (SML's ``d_ks[r]``)."""
    if radius < 0:
        raise ValueError(f"radius must be >= 0, got {radius}")
    ax = torch.arange(-radius, radius + 1, device=device)
    return ((ax.view(-1, 1).abs() + ax.view(1, -1).abs()) <= radius).float()


def gaussian_kernel(size: int = 7, sigma: float = 1.0, device: str | torch.device = "cpu") -> torch.Tensor:
    """Normalised ``size x size`` Gaussian (SML's smoothing kernel)."""
    ax = torch.arange(size, device=device, dtype=torch.float32) - (size - 1) / 2.0
    g = torch.exp(-(ax.view(-1, 1) ** 2 + ax.view(1, -1) ** 2) / (2.0 * sigma**2))
    return g / g.sum()


def _shifts(x: torch.Tensor, offsets: list[tuple[int, int]], fill: float | bool) -> list[torch.Tensor]:
    """Views of ``N x H x W`` ``x`` shifted by (dy, dx) in -1..1, outside filled with ``fill``."""
    h, w = x.shape[-2:]
    p = F.pad(x.unsqueeze(1), (1, 1, 1, 1), value=fill).squeeze(1)
    return [p[:, 1 + dy:1 + dy + h, 1 + dx:1 + dx + w] for dy, dx in offsets]


_CROSS = [(0, 0), (-1, 0), (1, 0), (0, -1), (0, 1)]
_SQUARE = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)]


def find_boundaries(prediction: torch.Tensor) -> torch.Tensor:
    """Bool ``N x H x W``: grey dilation (3x3 cross) != grey erosion (3x3 square) of the label map.

    Borders behave like kornia's geodesic border (padding never wins the max/min). Shifted
    element-wise max/min: much faster on CPU than max-pooling with a cross.
    """
    p = prediction.float()
    dil = torch.stack(_shifts(p, _CROSS, float("-inf"))).amax(0)
    ero = torch.stack(_shifts(p, _SQUARE, float("inf"))).amin(0)
    return dil != ero


def _cross_dilate(m: torch.Tensor) -> torch.Tensor:
    """Binary dilation of ``N x H x W`` float 0/1 masks by the 3x3 cross (L1 ball of radius 1)."""
    return torch.stack(_shifts(m, _CROSS, 0.0)).amax(0)


def expand_boundaries(boundaries: torch.Tensor, radius: int) -> torch.Tensor:
    """Binary dilation of ``N x H x W`` boundaries by the L1 ball of ``radius`` (0 = unchanged).

    Dilating ``radius`` times by the cross equals one dilation by :func:`l1_ball_kernel` (that is how
    SML builds its kernels) and is much cheaper on CPU than a 1-channel convolution.
    """
    if radius == 0:
        return boundaries
    m = boundaries.float()
    for _ in range(radius):
        m = _cross_dilate(m)
    return m > 0.5


def boundary_suppression(score: torch.Tensor, prediction: torch.Tensor, boundary_width: int = 4,
                         boundary_iteration: int = 4) -> torch.Tensor:
    """SML boundary suppression of ``score`` (``N x H x W``) given the predicted labels ``N x H x W``."""
    if boundary_iteration <= 0 or boundary_width <= 0:
        return score
    if boundary_width % boundary_iteration != 0:
        raise ValueError(f"boundary_width ({boundary_width}) must be a multiple of boundary_iteration "
                         f"({boundary_iteration})")
    diff = boundary_width // boundary_iteration
    boundaries = find_boundaries(prediction)
    out = score.unsqueeze(1)
    for it in range(boundary_iteration):
        prev = out
        radius = 0 if it == boundary_iteration - 1 else boundary_width - diff * it - 1
        non_boundary = (~expand_boundaries(boundaries, radius)).unsqueeze(1).to(score.dtype)
        # 3x3 sums (SML: a conv with a ones kernel over replication-padded maps)
        y = F.avg_pool2d(F.pad(out * non_boundary, (1, 1, 1, 1), mode="replicate"), 3, 1) * 9.0
        count = (F.avg_pool2d(F.pad(non_boundary, (1, 1, 1, 1), mode="replicate"), 3, 1) * 9.0).round()
        avg = torch.where(count == 0, prev, y / count.clamp_min(1.0))
        out = torch.where(non_boundary == 0, avg, prev)  # update boundary pixels only
    return out.squeeze(1)


def dilated_smoothing(score: torch.Tensor, kernel_size: int = 7, dilation: int = 6, sigma: float = 1.0) -> torch.Tensor:
    """Dilated Gaussian smoothing of ``N x H x W`` with replication padding (same size out)."""
    k = gaussian_kernel(kernel_size, sigma, score.device).to(score.dtype).view(1, 1, kernel_size, kernel_size)
    pad = dilation * (kernel_size // 2)
    x = F.pad(score.unsqueeze(1), (pad,) * 4, mode="replicate")
    return F.conv2d(x, k, dilation=dilation).squeeze(1)


def max_logit(logits: torch.Tensor) -> torch.Tensor:
    return logits.max(dim=1).values


def sml_uncertainty(logits: torch.Tensor, prediction: torch.Tensor | None = None, boundary_width: int = 4,
                    boundary_iteration: int = 4, kernel_size: int = 7, dilation: int = 6, sigma: float = 1.0,
                    suppress_boundaries: bool = True, smooth: bool = True,
                    max_logits: torch.Tensor | None = None) -> torch.Tensor:
    """Minus the post-processed max logit, ``N x H x W`` (no standardisation, as in the paper).

    ``max_logits`` (with ``prediction``): the caller's ``logits.max(1)``, so the 40-channel reduction
    runs once per frame (it costs as much as the whole post-processing at 320x240)."""
    _check_logits(logits)
    if max_logits is not None and prediction is not None:
        ml, pred = max_logits, prediction
    else:
        ml, pred = logits.max(dim=1)
        if prediction is not None:
            pred = prediction
    score = ml.float()
    if suppress_boundaries:
        score = boundary_suppression(score, pred, boundary_width, boundary_iteration)
    if smooth:
        score = dilated_smoothing(score, kernel_size, dilation, sigma)
    return -score


def softmax_entropy(logits: torch.Tensor, normalise: bool = False) -> torch.Tensor:
    """Softmax entropy ``N x H x W`` (nats; divided by log C when ``normalise``)."""
    _check_logits(logits)
    logp = F.log_softmax(logits.float(), dim=1)
    h = -(logp.exp() * logp).sum(1)
    return h / math.log(logits.shape[1]) if normalise and logits.shape[1] > 1 else h


def compute_uncertainty(logits: torch.Tensor, method: str = "sml", prediction: torch.Tensor | None = None,
                        max_logits: torch.Tensor | None = None, **params: Any) -> torch.Tensor:
    """Uncertainty ``N x H x W`` (higher = more uncertain) by ``method`` in :data:`METHODS`;
    ``max_logits``: the caller's ``logits.max(1).values`` (with ``prediction``), not recomputed."""
    check_method(method)
    if method == "sml":
        return sml_uncertainty(logits, prediction, max_logits=max_logits, **params)
    if method == "maxlogit":
        _check_logits(logits)
        return -(max_logit(logits) if max_logits is None else max_logits).float()
    return softmax_entropy(logits, **params)


def confident(uncertainty: torch.Tensor | np.ndarray, delta: float) -> torch.Tensor | np.ndarray:
    """Inlier mask ``uncertainty < delta`` (the paper's cert(v) > delta with cert = max logit)."""
    return uncertainty < delta


def _check_logits(logits: torch.Tensor) -> None:
    if not isinstance(logits, torch.Tensor) or logits.ndim != 4:
        raise ValueError(f"logits must be a torch tensor N x C x H x W, got "
                         f"{getattr(logits, 'shape', type(logits))}")


# ---------------------------------------------------------------------------------------------
# Evaluation / calibration helpers (numpy; used by pretrain and tests)
# ---------------------------------------------------------------------------------------------


def auroc(scores_pos: np.ndarray, scores_neg: np.ndarray) -> float:
    """Area under the ROC curve for "positives score higher" (Mann-Whitney U, ties counted half)."""
    pos = np.asarray(scores_pos, dtype=np.float64).ravel()
    neg = np.asarray(scores_neg, dtype=np.float64).ravel()
    if len(pos) == 0 or len(neg) == 0:
        raise ValueError(f"auroc needs both classes, got {len(pos)} positives and {len(neg)} negatives")
    allv = np.concatenate([pos, neg])
    order = np.argsort(allv, kind="mergesort")
    ranks = np.empty(len(allv), dtype=np.float64)
    sv = allv[order]
    # average ranks of ties
    starts = np.r_[0, np.flatnonzero(np.diff(sv)) + 1]
    ends = np.r_[starts[1:], len(sv)]
    avg = (starts + ends - 1) / 2.0 + 1.0
    ranks[order] = np.repeat(avg, ends - starts)
    u = ranks[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2.0
    return float(u / (len(pos) * len(neg)))


def calibrate_delta(unc_known: np.ndarray, unc_novel: np.ndarray | None = None,
                    known_correct: np.ndarray | None = None, percentile: float = 50.0) -> dict[str, Any]:
    """Inlier threshold ``delta`` for a model from held-out pixels.

    With novel pixels: the threshold maximising Youden's J (TPR_known - FPR_novel, i.e. balanced
    accuracy of "confident <=> known class") over the uncertainty quantiles. Without: the
    ``percentile`` of uncertainty on known pixels (those predicted correctly when given). Returns
    the chosen ``delta`` and diagnostics (rates, AUROC) for the checkpoint meta.
    """
    k = np.asarray(unc_known, dtype=np.float64).ravel()
    if known_correct is not None:
        k = k[np.asarray(known_correct, dtype=bool).ravel()]
    if len(k) == 0:
        raise ValueError("calibrate_delta needs known-class pixels")
    info: dict[str, Any] = {"percentile": float(percentile), "percentile_delta": float(np.percentile(k, percentile))}
    if unc_novel is None or len(np.asarray(unc_novel)) == 0:
        info.update(delta=info["percentile_delta"], criterion=f"percentile {percentile} of known-pixel uncertainty")
        return info
    n = np.asarray(unc_novel, dtype=np.float64).ravel()
    cand = np.unique(np.quantile(np.concatenate([k, n]), np.linspace(0.01, 0.99, 197)))
    ks, ns = np.sort(k), np.sort(n)
    tpr = np.searchsorted(ks, cand, side="left") / len(ks)  # known with u < delta
    fpr = np.searchsorted(ns, cand, side="left") / len(ns)  # novel with u < delta
    j = tpr - fpr
    best = int(np.argmax(j))
    info.update(delta=float(cand[best]), criterion="max Youden J (known confident vs novel uncertain)",
                tpr_known=float(tpr[best]), fpr_novel=float(fpr[best]), auroc=auroc(n, k))
    return info


def params_from_meta(meta: Mapping[str, Any]) -> tuple[str, dict[str, Any]]:
    """(method, params) stored in ``meta["uncertainty"]`` (defaults: SML with the paper's parameters)."""
    u = dict(meta.get("uncertainty", {}))
    return u.get("method", "sml"), dict(u.get("params", {}))
