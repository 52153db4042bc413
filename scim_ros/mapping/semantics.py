"""Per-voxel semantics: class-count votes, the running mean of the pixel uncertainty, and reading
them back as (label, votes, uncertainty).

Counts are stored as uint16 (saturating) or float32; torch cannot index uint16, so uint16 counts
are handled through an int16 bit view.  A voxel's label is the argmax of its counts (ties to the
lowest class id), 0 without votes; its uncertainty is NaN without any.
"""

from __future__ import annotations

import numpy as np
import torch

from scim_ros.mapping.tensors import from_numpy, gather, scatter_
from scim_ros.mapping.volume import TsdfVolume

__all__ = ["class_counts", "counts_int32", "fuse", "gather_counts", "lookup", "u16_inc", "voxel_semantics"]


def u16_inc(x: torch.Tensor) -> torch.Tensor:
    """Saturating +1 on uint16 values held in an int16 view (torch cannot write uint16): 0xFFFF is -1
    there and stays; every other value + 1 wraps in int16 exactly as the uint16 value increments."""
    return torch.where(x == -1, x, x + 1)


def counts_int32(raw: torch.Tensor) -> torch.Tensor:
    """Stored class counts (int16 view of uint16, or float32) as int32."""
    return raw.to(torch.int32) & 0xFFFF if raw.dtype == torch.int16 else raw.to(torch.int32)


def voxel_semantics(cnt: torch.Tensor, unc_mean: torch.Tensor, unc_weight: torch.Tensor
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(labels int64, votes int64, uncertainty float32) of voxels from their int32 class counts and
    uncertainty mean / weight: the label is the argmax (ties -> lowest id; torch returns the first
    maximum), 0 without votes; the uncertainty NaN without any."""
    best, arg = cnt.max(dim=1)
    labels = torch.where(best > 0, arg + 1, torch.zeros_like(arg))
    votes = cnt.sum(dim=1, dtype=torch.int64)
    return labels, votes, torch.where(unc_weight > 0, unc_mean, torch.full_like(unc_mean, float("nan")))


def gather_counts(volume: TsdfVolume, lin: torch.Tensor) -> torch.Tensor:
    """(N, num_classes) int32 class counts of flat voxel indices (all >= 0)."""
    return counts_int32(volume.raw_counts()[lin])


def lookup(volume: TsdfVolume, lin: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(labels int64, votes int64, uncertainty float32 NaN=none) of flat voxel indices (all >= 0).

    Many pixels share a voxel: the class counts are read once per distinct voxel."""
    if lin.shape[0] == 0:
        e = torch.zeros((0,), dtype=torch.int64, device=volume.tdev)
        return e, e, torch.zeros((0,), dtype=torch.float32, device=volume.tdev)
    uniq, inv = torch.unique(lin, return_inverse=True)
    labels, votes, unc = voxel_semantics(gather_counts(volume, uniq),
                                         volume.attr("unc_mean").reshape(-1)[uniq],
                                         volume.attr("unc_weight").reshape(-1)[uniq])
    return labels[inv], votes[inv], unc[inv]


def class_counts(volume: TsdfVolume, voxel_ids: np.ndarray) -> np.ndarray:
    """(N, num_classes) vote counts of voxels by global id (zeros for ids not in the map now)."""
    ids = np.asarray(voxel_ids, dtype=np.int64).reshape(-1)
    out = np.zeros((ids.shape[0], volume.num_classes), dtype=np.int64)
    ok = ids >= 0
    if not ok.any():
        return out
    coords = torch.as_tensor(volume.voxel_coords_of(ids[ok]), device=volume.tdev)
    lin = volume.linear_of_coords(coords)
    # a slot may have been cleared and reused by another block: check the uid too
    lin = torch.where(volume.linear_to_ids(lin) == torch.as_tensor(ids[ok], device=volume.tdev), lin, -1)
    good = lin >= 0
    cnt = gather_counts(volume, lin[good])
    sub = np.zeros((int(ok.sum()), volume.num_classes), dtype=np.int64)
    sub[good.cpu().numpy()] = cnt.cpu().numpy()
    out[ok] = sub
    return out


def fuse(volume: TsdfVolume, lin: torch.Tensor, pix: torch.Tensor, sdf: torch.Tensor, band: float,
         labels: np.ndarray | None, uncertainty: np.ndarray | None) -> tuple[int, int]:
    """Vote for the voxels ``lin`` (flat indices) seen at pixels ``pix`` (flat) at signed distance
    ``sdf`` (m): a voxel within ``band`` m of the surface gets one vote for its pixel's label (label
    0 does not vote) and its pixel's uncertainty in its running mean; pixels of non-finite
    uncertainty are dropped.  Returns (votes dropped for non-finite uncertainty, label votes)."""
    tdev = volume.tdev
    dropped = 0
    vote = sdf.abs() < band
    if labels is not None:
        lab = gather(from_numpy(labels).reshape(-1).to(tdev), pix)  # gather first, convert the voters only
        vote &= lab != 0
    if uncertainty is not None:
        unc = gather(from_numpy(uncertainty, np.float32).to(tdev).reshape(-1), pix)
        fin = torch.isfinite(unc)
        if not bool(fin.all()):
            dropped = int((vote & ~fin).sum())
            vote &= fin
    idx = vote.nonzero().squeeze(1)
    lin = gather(lin, idx)   # distinct voxels: every (voxel, class) pair below is written once
    votes = 0
    if labels is not None and idx.numel():
        flat = lin * volume.num_classes + (gather(lab, idx).to(torch.int64) - 1)
        counts = volume.attr("counts").reshape(-1)
        if volume.counts_dtype == "uint16":
            c16 = counts.view(torch.int16)
            scatter_(c16, flat, u16_inc(gather(c16, flat)))
        else:
            scatter_(counts, flat, gather(counts, flat) + 1.0)
        votes = int(idx.numel())
    if uncertainty is not None and idx.numel():
        um = volume.attr("unc_mean").reshape(-1)
        uw = volume.attr("unc_weight").reshape(-1)
        wu = gather(uw, lin)
        scatter_(um, lin, (gather(um, lin) * wu + gather(unc, idx)) / (wu + 1.0))
        scatter_(uw, lin, wu + 1.0)
    return dropped, votes
