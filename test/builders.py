"""Builders of small synthetic inputs shared by tests of several subpackages (the fixtures in conftest.py
hand them to tests; module-level helpers import them from here)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from scim_ros.discovery import samples as sm


def fake_records(n: int = 16, novel: bool = True, H: int = 48, W: int = 48, F: int = 16, seed: int = 0,
                 split: bool = True, colour_noise: bool = True):
    """Wall | floor | object; the map labels the object half floor, half cabinet and is unsure of it
    (``split=False``: all cabinet, which the paper's merge rule folds into cabinet)."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(3, F))
    region = np.zeros((H, W), int)
    region[:, W // 3:2 * W // 3] = 1
    region[:, 2 * W // 3:] = 2
    recs = []
    for i in range(n):
        labels = np.array([1, 2, 3])[region].astype(np.uint16)
        unc = (0.1 + 0.1 * rng.random((H, W))).astype(np.float32)
        if novel:
            if split:
                labels[(region == 2) & (np.arange(H)[:, None] % 16 < 8)] = 2
            unc[region == 2] += 2.0
        vox = (np.arange(H * W).reshape(H, W) + i * H * W).astype(np.int64)
        rendering = SimpleNamespace(depth=np.full((H, W), 2.0, np.float32), labels=labels, uncertainty=unc,
                                    voxel_ids=vox)
        reg8 = region[4::8, 4::8]
        feats = (centres[reg8] + 0.3 * rng.normal(size=reg8.shape + (F,))).transpose(2, 0, 1).astype(np.float32)
        col = np.array([[200, 50, 50], [50, 200, 50], [50, 50, 200]], np.uint8)[region]
        if colour_noise:
            col = np.clip(col.astype(int) + rng.integers(-10, 10, col.shape), 0, 255).astype(np.uint8)
        recs.append(sm.FrameRecord(index=i, stamp_ns=i * 10**8, color=col, pose=np.eye(4),
                                   K=np.array([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]]),
                                   rendering=rendering, pred_labels=labels.copy(), features=feats))
    return recs


def make_record(index: int, H: int = 48, W: int = 64, F: int = 4, hole: bool = True, features: bool = True,
                depth: float = 2.0) -> sm.FrameRecord:
    rng = np.random.default_rng(index)
    vox = (np.arange(H * W).reshape(H, W) + 1000 * index).astype(np.int32)
    labels = np.ones((H, W), np.uint16)
    labels[:, W // 2:] = 2
    unc = np.full((H, W), 0.1, np.float32)
    d = np.full((H, W), depth, np.float32)
    if hole:  # left 16 columns: no map hit
        vox[:, :16] = -1
        labels[:, :16] = 0
        unc[:, :16] = np.nan
        d[:, :16] = 0
    rendering = SimpleNamespace(depth=d, labels=labels, uncertainty=unc, voxel_ids=vox)
    K = np.array([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, 3.0]
    return sm.FrameRecord(index=index, stamp_ns=index * 1000, color=rng.integers(0, 255, (H, W, 3), dtype=np.uint8),
                          pose=pose, K=K, rendering=rendering, pred_labels=labels.copy(),
                          entropy=np.full((H // 8, W // 8), 0.25, np.float32),
                          features=rng.normal(size=(F, H // 8, W // 8)).astype(np.float32) if features else None)
