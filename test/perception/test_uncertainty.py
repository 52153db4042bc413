"""Uncertainty: SML boundary suppression + dilated smoothing (no standardisation), entropy, AUROC."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from scim_ros.perception import uncertainty as unc


@pytest.mark.parametrize("r", [1, 2, 3, 4])
def test_l1_ball_kernels_are_nonzero_diamonds(r: int) -> None:
    k = unc.l1_ball_kernel(r).numpy()
    assert k.shape == (2 * r + 1, 2 * r + 1)
    assert k.sum() == 2 * r * r + 2 * r + 1  # number of lattice points with |dy| + |dx| <= r
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    np.testing.assert_array_equal(k, (np.abs(yy) + np.abs(xx) <= r).astype(np.float32))
    assert k[0, 0] == 0 and k[0, r] == 1  # a ball, not a square, and not empty


def test_expand_boundaries_grows_l1_ball() -> None:
    b = torch.zeros(1, 11, 11, dtype=torch.bool)
    b[0, 5, 5] = True
    for r in (0, 1, 3):
        e = unc.expand_boundaries(b, r)[0].numpy()
        yy, xx = np.mgrid[-5:6, -5:6]
        np.testing.assert_array_equal(e, np.abs(yy) + np.abs(xx) <= r)


def test_find_boundaries_two_pixels_wide() -> None:
    pred = torch.zeros(1, 6, 8, dtype=torch.long)
    pred[:, :, 4:] = 3
    b = unc.find_boundaries(pred)[0].numpy()
    assert b[:, 3].all() and b[:, 4].all() and b.sum() == 12


def _reference_suppression(score: np.ndarray, pred: np.ndarray, width: int = 4, iters: int = 4) -> np.ndarray:
    """Loop transcription of SML's BoundarySuppressionWithSmoothing (boundary part), one image."""
    h, w = score.shape
    dil = np.zeros_like(pred)
    ero = np.zeros_like(pred)
    for y in range(h):
        for x in range(w):
            cross = [pred[yy, xx] for yy, xx in ((y, x), (y - 1, x), (y + 1, x), (y, x - 1), (y, x + 1))
                     if 0 <= yy < h and 0 <= xx < w]
            sq = pred[max(0, y - 1):y + 2, max(0, x - 1):x + 2]
            dil[y, x], ero[y, x] = max(cross), sq.min()
    bnd = dil != ero
    out = score.astype(np.float64).copy()
    for it in range(iters):
        r = 0 if it == iters - 1 else width - (width // iters) * it - 1
        exp = np.zeros_like(bnd)
        for y, x in zip(*np.nonzero(bnd)):
            for yy in range(max(0, y - r), min(h, y + r + 1)):
                for xx in range(max(0, x - r), min(w, x + r + 1)):
                    if abs(yy - y) + abs(xx - x) <= r:
                        exp[yy, xx] = True
        nb = ~exp
        prev = out.copy()
        pad_v = np.pad(out * nb, 1, mode="edge")
        pad_m = np.pad(nb.astype(np.float64), 1, mode="edge")
        for y in range(h):
            for x in range(w):
                if nb[y, x]:
                    continue
                s, c = pad_v[y:y + 3, x:x + 3].sum(), pad_m[y:y + 3, x:x + 3].sum()
                out[y, x] = prev[y, x] if c == 0 else s / c
    return out


def test_boundary_suppression_matches_reference_and_changes_boundaries() -> None:
    rng = np.random.default_rng(3)
    pred = np.zeros((20, 24), np.int64)
    pred[4:14, 5:15] = 2
    pred[12:, 16:] = 7
    score = rng.normal(5.0, 1.0, pred.shape)
    b = unc.find_boundaries(torch.from_numpy(pred)[None])[0].numpy()
    score[b] = 0.0  # low max logit on class boundaries, as for real networks
    got = unc.boundary_suppression(torch.from_numpy(score).float()[None], torch.from_numpy(pred)[None])[0].numpy()
    ref = _reference_suppression(score, pred)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)
    assert (got[b] > 1.0).mean() > 0.9  # suppression replaced boundary values with interior ones
    far = ~unc.expand_boundaries(torch.from_numpy(b)[None], 3)[0].numpy()
    np.testing.assert_allclose(got[far], score[far], rtol=1e-6)  # interior untouched


def test_dilated_smoothing_keeps_constants_and_size() -> None:
    s = torch.full((2, 30, 40), 3.5)
    out = unc.dilated_smoothing(s)
    assert out.shape == s.shape and torch.allclose(out, s)
    k = unc.gaussian_kernel(7, 1.0)
    assert abs(float(k.sum()) - 1.0) < 1e-6 and float(k[3, 3]) == float(k.max())


def test_sml_batched_equals_single_and_sign() -> None:
    torch.manual_seed(0)
    logits = torch.randn(3, 5, 32, 40) * 3
    u = unc.sml_uncertainty(logits)
    assert u.shape == (3, 32, 40)
    for i in range(3):
        torch.testing.assert_close(u[i:i + 1], unc.sml_uncertainty(logits[i:i + 1]))
    raw = unc.sml_uncertainty(logits, suppress_boundaries=False, smooth=False)
    torch.testing.assert_close(raw, -logits.max(1).values)  # higher = more uncertain
    assert not torch.allclose(u, raw)


def test_entropy_and_methods() -> None:
    logits = torch.zeros(1, 8, 4, 4)
    assert torch.allclose(unc.softmax_entropy(logits), torch.full((1, 4, 4), float(np.log(8))))
    logits[:, 2] = 50.0
    assert float(unc.softmax_entropy(logits).max()) < 1e-6
    for m in unc.METHODS:
        assert unc.compute_uncertainty(logits, m).shape == (1, 4, 4)
    with pytest.raises(ValueError, match="unknown"):
        unc.compute_uncertainty(logits, "nope")


def test_auroc_matches_rank_definition() -> None:
    rng = np.random.default_rng(0)
    pos, neg = rng.normal(1, 1, 500), rng.normal(0, 1, 700)
    brute = ((pos[:, None] > neg[None]).sum() + 0.5 * (pos[:, None] == neg[None]).sum()) / (500 * 700)
    assert unc.auroc(pos, neg) == pytest.approx(brute)
    assert unc.auroc([1, 1], [1, 1]) == pytest.approx(0.5)


def test_calibrate_delta_separates() -> None:
    rng = np.random.default_rng(0)
    info = unc.calibrate_delta(rng.normal(-6, 1, 5000), rng.normal(-2, 1, 1000))
    assert -5.0 < info["delta"] < -3.0 and info["auroc"] > 0.95
    only = unc.calibrate_delta(rng.normal(-6, 1, 5000), percentile=90)
    assert only["delta"] == pytest.approx(only["percentile_delta"])


# minimum AUROC (novel vs known pixels, held-out evaluation scenes) of the shipped base model: it measures
# 0.914, the same with torch's and oneDNN's kernels restricted to older instruction sets
MIN_AUROC = {"default": 0.8}


@pytest.mark.slow
def test_uncertainty_separates_novel_objects_with_base_model() -> None:
    """SML uncertainty of the shipped base model flags novel objects (TV, books, towel).

    Scenes are evaluation seeds (never seen in training), all 3 novel classes. The weights are fixed (the
    shipped file), and float32 inference differs between CPUs only in the last bits, so the margin over
    the bound does not depend on the CPU.
    """
    from scim_ros.adaptation import pretrain
    from scim_ros.data import classes
    from scim_ros.perception import segmentation as seg

    name = "default"
    s = seg.load_checkpoint(pretrain.cached_base_model(name))
    cfg = s.meta["train"]["config"]
    torch.set_num_threads(1)
    frames = pretrain.load_frames([0, 1, 2], 8, cfg["width"], cfg["height"], novel=lambda _: classes.NOVEL_CLASS_IDS)
    r = s.predict(frames.rgb, batch_size=8, return_logits=False)
    novel = np.isin(frames.labels, classes.NOVEL_CLASS_IDS)
    known = pretrain.labels_to_targets(frames.labels) != pretrain.IGNORE_INDEX
    assert novel.sum() > 1000 and known.sum() > 10000
    a = unc.auroc(r.uncertainty[novel], r.uncertainty[known])
    print(f"AUROC novel vs known ({name} model, SML): {a:.3f}")
    assert a >= MIN_AUROC[name], f"AUROC {a:.3f} of the {name} model below {MIN_AUROC[name]}"
    # and the calibrated delta splits them better than chance
    conf = r.uncertainty < s.delta
    assert conf[known].mean() > conf[novel].mean()
