"""Baselines: MCL on graphs with known communities, Nakajima's distance/optimisation, Uhlemeyer segments."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import sparse
from sklearn.metrics import adjusted_rand_score

from scim_ros.evaluation.baselines import (
    BaselineError,
    NakajimaClustering,
    label_segments,
    markov_cluster,
    matched_miou_fallback,
    nakajima_distance,
    nakajima_embedding,
    normalised_entropy,
    optimise_nakajima,
    segment_features,
    uhlemeyer_pseudolabels,
)


def _community_graph(sizes: list[int], p_in: float = 0.9, p_out: float = 0.02, seed: int = 0
                     ) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    truth = np.repeat(np.arange(len(sizes)), sizes)
    same = truth[:, None] == truth[None, :]
    A = np.where(same, rng.random(same.shape) < p_in, rng.random(same.shape) < p_out).astype(float)
    A = np.triu(A, 1)
    A = A + A.T
    return A, truth


def test_mcl_recovers_known_communities() -> None:
    A, truth = _community_graph([12, 15, 9, 20])
    labels = markov_cluster(A, inflation=2.0)
    assert adjusted_rand_score(truth, labels) == pytest.approx(1.0)
    assert labels[0] == 0                                         # numbered by first node
    # the same on sparse input (the large-graph path)
    labels_sp = markov_cluster(sparse.csr_matrix(A), inflation=2.0)
    assert np.array_equal(labels, labels_sp)


def test_mcl_inflation_controls_granularity() -> None:
    A, truth = _community_graph([10, 10], p_in=1.0, p_out=0.1, seed=2)
    coarse = markov_cluster(A, inflation=1.2)
    fine = markov_cluster(A, inflation=2.0)
    assert adjusted_rand_score(truth, fine) == pytest.approx(1.0)
    assert coarse.max() == 0                                      # weak inflation merges both blocks


def test_mcl_edge_cases_and_bad_input() -> None:
    assert markov_cluster(np.zeros((0, 0))).size == 0
    assert np.array_equal(markov_cluster(np.zeros((3, 3))), [0, 1, 2])    # isolated nodes: own clusters
    with pytest.raises(BaselineError, match="inflation"):
        markov_cluster(np.eye(3), inflation=1.0)
    with pytest.raises(BaselineError, match="square"):
        markov_cluster(np.ones((3, 2)))
    with pytest.raises(BaselineError, match="non-negative"):
        markov_cluster(-np.ones((2, 2)))


def test_nakajima_distance_formula() -> None:
    seg = np.array([[3.0, 4.0], [0.0, 2.0]])
    geo = np.array([[1.0, 0.0], [0.0, 5.0]])
    h = np.array([0.25, 0.5])
    a, b = nakajima_embedding(seg, h, geo)
    d = nakajima_distance(a, b, a, b)
    fs = seg / np.linalg.norm(seg, axis=1, keepdims=True)
    fg = geo / np.linalg.norm(geo, axis=1, keepdims=True)
    expected = (np.linalg.norm((1 - h[0]) * fs[0] - (1 - h[1]) * fs[1])
                + np.linalg.norm(h[0] * fg[0] - h[1] * fg[1]))
    assert d[0, 1] == pytest.approx(expected)
    assert d[0, 0] == pytest.approx(0.0)
    assert normalised_entropy(np.array([0.0, np.log(40), np.nan]), 40).tolist() == [0.0, 1.0, 1.0]


def _blobs(n_per: int, centres: np.ndarray, noise: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    truth = np.repeat(np.arange(len(centres)), n_per)
    return centres[truth] + noise * rng.standard_normal((truth.size, centres.shape[1])), truth


def test_nakajima_clusters_and_assigns_by_nearest_sample() -> None:
    centres = np.eye(4)[:3] * 1.0
    seg, truth = _blobs(15, centres, 0.05, 0)
    h = np.full(len(seg), 0.1)
    model = NakajimaClustering(eta=10.0, inflation=2.0, use_geometry=False).fit(seg, h)
    assert adjusted_rand_score(truth, model.labels_) == pytest.approx(1.0)
    q, qt = _blobs(5, centres, 0.05, 1)
    pred = model.predict(q, np.full(len(q), 0.1))
    assert adjusted_rand_score(qt, pred) == pytest.approx(1.0)
    with pytest.raises(BaselineError, match="geometric"):
        NakajimaClustering(use_geometry=True).fit(seg, h)
    with pytest.raises(BaselineError, match="before fit"):
        NakajimaClustering(use_geometry=False).predict(seg, h)


def test_nakajima_optimisation_finds_good_parameters() -> None:
    centres = np.eye(4)[:3]
    seg, truth = _blobs(12, centres, 0.08, 3)
    rng = np.random.default_rng(4)
    geo = rng.standard_normal((len(seg), 5))     # uninformative geometry, weighted down by low entropy
    h = np.full(len(seg), 0.05)
    target = truth + 1
    confident = np.ones(len(seg), bool)
    rec = optimise_nakajima(seg, h, geo, target, confident, use_geometry=True, n_calls=10, seed=0,
                            objective=matched_miou_fallback)
    assert len(rec["history"]) == 10
    assert rec["score"] > 0.9
    assert rec["score"] == pytest.approx(matched_miou_fallback(rec["labels"], target))
    with pytest.raises(BaselineError, match="confident"):
        optimise_nakajima(seg, h, geo, target, np.zeros(len(seg), bool), n_calls=2)


def test_matched_miou_fallback() -> None:
    labels = np.array([1, 1, 2, 2, 3, 0])
    assert matched_miou_fallback(np.array([5, 5, 7, 7, 9, 1]), labels) == pytest.approx(1.0)
    assert matched_miou_fallback(np.array([0, 0, 0, 0, 0, 0]), labels) == pytest.approx((0.4 + 0 + 0) / 3)


def test_uhlemeyer_segments_on_hand_made_image() -> None:
    lab = np.zeros((12, 12), np.uint16)
    lab[:, :6] = 1                   # one wall segment
    lab[1:4, 7:10] = 5               # chair blob A
    lab[7:11, 7:11] = 5              # chair blob B (not connected to A)
    lab[11, 0] = 3                   # a single-pixel segment at the border of the wall
    unc = np.full(lab.shape, 0.1)
    unc[7:11, 7:11] = 0.9            # blob B is uncertain
    unc[11, 0] = 0.9
    s = label_segments(lab, unc, delta=0.5, min_pixels=2)
    assert len(s) == 4
    assert sorted(s.label.tolist()) == [1, 3, 5, 5]
    b = s.image[8, 8]
    a = s.image[2, 8]
    assert a != b and s.label[a] == s.label[b] == 5
    assert s.size[b] == 16 and s.size[a] == 9
    assert s.novel[b] and not s.novel[a]
    assert s.uncertainty[b] == pytest.approx(0.9)
    tiny = s.image[11, 0]
    assert s.small[tiny] and not s.novel[tiny]
    assert (s.image[lab == 0] == -1).all()
    # diagonal neighbours are connected with 8-connectivity, not with 4
    d = np.zeros((4, 4), np.uint16)
    d[0, 0] = d[1, 1] = 2
    assert len(label_segments(d, np.zeros((4, 4)), 0.5)) == 1
    assert len(label_segments(d, np.zeros((4, 4)), 0.5, connectivity=4)) == 2
    # per-segment mean features on a coarser grid, weighted by pixels
    feats = np.zeros((2, 3, 3))
    feats[0] = np.arange(9).reshape(3, 3)
    feats[1] = 1.0
    f = segment_features(s, feats)
    assert f.shape == (4, 2)
    # blob B covers grid cells (1,1) 1 px, (1,2) 3 px, (2,1) 3 px, (2,2) 9 px
    assert f[b, 0] == pytest.approx((4 * 1 + 5 * 3 + 7 * 3 + 8 * 9) / 16)
    assert f[:, 1] == pytest.approx(1.0)
    fb = segment_features(s, feats, which=s.novel)
    assert fb.shape == (1, 2) and fb[0, 0] == pytest.approx(f[b, 0])


def test_uhlemeyer_pseudolabels_take_the_largest_cluster() -> None:
    rng = np.random.default_rng(0)
    H = W = 24
    labels, unc, feats = [], [], []
    v1, v2 = np.zeros(16), np.zeros(16)
    v1[0], v2[1] = 10.0, 10.0
    for i in range(30):
        lab = np.ones((H, W), np.uint16)
        lab[:, W // 2:] = 2
        u = np.full((H, W), 0.1, np.float32)
        f = rng.standard_normal((16, 3, 3)) * 0.1
        lab[2:8, 2:8] = 7            # uncertain blob of the big group (feature v1), in every frame
        u[2:8, 2:8] = 0.9
        f[:, 0, 0] += v1
        if i % 3 == 0:               # a second, rarer uncertain object (feature v2)
            lab[16:22, 16:22] = 9
            u[16:22, 16:22] = 0.9
            f[:, 2, 2] += v2
        labels.append(lab)
        unc.append(u)
        feats.append(f)
    res = uhlemeyer_pseudolabels(labels, unc, feats, delta=0.5, min_segment_pixels=4, seed=0)
    assert res.n_novel_segments == 40
    assert res.chosen_cluster is not None and res.cluster_sizes[res.chosen_cluster] == 30
    pl = res.pseudolabels[0]
    assert (pl[2:8, 2:8] == 41).all()          # largest cluster -> novel id 41
    assert (pl[16:22, 16:22] == 0).all()       # the other uncertain segment is ignored
    assert pl[12, 1] == 1 and pl[12, 20] == 2  # confident segments keep the prediction
    assert res.classes[41]["name"] == "c1"
    assert set(res.classes) == {1, 2, 41}
    with pytest.raises(BaselineError, match="equal"):
        uhlemeyer_pseudolabels(labels, unc[:2], feats, delta=0.5)


# ---------------------------------------------------------------------------------------------
# Both baselines on a tiny synthetic trajectory, through the real map and rendering. The
# "network" is derived from the ground truth (fast and known): the television (novel) is predicted
# as otherfurniture with high uncertainty / entropy; features are one-hot ground truth + noise.
TV = 25


def _gt_predict_fn(frames):
    from scim_ros.perception.segmentation import SegmentationResult

    rng = np.random.default_rng(0)
    out = {k: [] for k in ("features", "labels", "uncertainty", "entropy")}
    for f in frames:
        g = f.labels.astype(np.int64)
        tv = g == TV
        H, W = g.shape
        h, w = -(-H // 8), -(-W // 8)
        small = g[::8, ::8][:h, :w]
        feats = np.zeros((16, h, w), np.float32)
        feats[small % 16, np.arange(h)[:, None], np.arange(w)[None, :]] = 1.0
        out["features"].append(feats + 0.05 * rng.standard_normal(feats.shape).astype(np.float32))
        out["labels"].append(np.where(tv, 39, g).astype(np.uint16))
        out["uncertainty"].append(np.where(tv, 5.0, 0.5).astype(np.float32))
        out["entropy"].append(np.where(tv, 3.0, 0.2).astype(np.float32))
    return SegmentationResult(None, *(np.stack(out[k]) for k in ("features", "labels", "uncertainty", "entropy")))


@pytest.fixture(scope="module")
def trajectory():
    from scim_ros.data.scene import Scene
    from scim_ros.discovery.pipeline import build_records
    from scim_ros.mapping.semantic_map import SemanticMap
    from scim_ros.synth.cache import cached_scene

    frames = list(Scene.open(cached_scene(0, n_frames=20, width=160, height=120)[0]).frames())
    smap = SemanticMap(voxel_size=0.05)
    records = build_records(frames, None, smap, feature_step=1, predict_fn=_gt_predict_fn)
    return frames, records, smap


def test_baselines_on_a_mapped_trajectory(trajectory) -> None:
    from scim_ros.evaluation.baselines import nakajima_discover, uhlemeyer_from_records
    from scim_ros.evaluation.metrics import Evaluator

    frames, records, smap = trajectory
    # Uhlemeyer + map: the television's uncertain segments become novel class 41 (eps opened up: the
    # paper's 3.5 is tuned for thousands of segments, this trajectory has a few dozen)
    res = uhlemeyer_from_records(records, delta=2.0, use_map=True, eps=40.0, min_samples=3, min_segment_pixels=10)
    assert res.chosen_cluster is not None and 41 in res.classes
    ev = Evaluator()
    for f, p in zip(frames, res.pseudolabels):
        ev.update(f.labels, p)
    r = ev.result(novel_class_ids=(TV,))
    assert r["matching"].get(41) == TV and r["out_iou"] > 0.5
    with pytest.raises(BaselineError, match="segmenter"):
        uhlemeyer_from_records(records, delta=2.0, use_map=False)
    # Nakajima, segmentation only and with geometry: a dense clustering of every frame
    for geometry in (False, True):
        nk = nakajima_discover(records, delta=2.0, surface=smap.surface() if geometry else None,
                               use_geometry=geometry, n_calls=5, frame_step=5, samples_per_frame=40, seed=0)
        assert len(nk.clusters) == len(frames) and nk.clusters[0].shape == frames[0].labels.shape
        assert len(nk.optimisation["history"]) == 5
        ev = Evaluator(supervised_ids=())
        for f, c in zip(frames, nk.clusters):
            ev.update(f.labels, np.where(c < 0, 0, c + 1))
        r = ev.result(novel_class_ids=(TV,))
        assert r["miou"] > 0.3, (geometry, r["miou"])
    with pytest.raises(BaselineError, match="surface"):
        nakajima_discover(records, delta=2.0, use_geometry=True)


def test_nakajima_sample_positions() -> None:
    from types import SimpleNamespace

    from scim_ros.evaluation.baselines import sample_positions

    recs = [SimpleNamespace(features=np.zeros(1) if i % 5 == 0 else None) for i in range(45)]
    assert sample_positions(recs, 20) == [0, 20, 40]            # every 20th although features every 5th
    assert sample_positions(recs, 20, can_compute_features=True) == [0, 20, 40]
    recs = [SimpleNamespace(features=np.zeros(1) if i % 5 == 3 else None) for i in range(45)]
    assert sample_positions(recs, 20) == [3, 23, 43]
    with pytest.raises(BaselineError, match="no frame record has features"):
        sample_positions([SimpleNamespace(features=None)], 5)
