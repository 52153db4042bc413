"""Clustering stage (paper step 4): scales, fused distance, fast HDBSCAN, GP search, dense assignment."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from planted import planted_descriptors
from sklearn.metrics import v_measure_score

from scim_ros.discovery.distance import ClusteringInputError, FusedDistance, assign_nearest, compute_scales
from scim_ros.discovery.graph import FusedGraph, cluster_once
from scim_ros.discovery.hdbscan import eom_labels, labels_from_tree, plain_hdbscan, same_partition
from scim_ros.discovery.search import ClusterSearch, matched_miou, plot_trace, simplex_from_unit, unit_from_simplex


@pytest.fixture(scope="module")
def planted():
    return planted_descriptors(600, dims=(24, 8, 6), n_classes=5, n_novel=2, noise_fraction=0.0, spread=0.35, seed=3)


def _uniform(descs):
    return {k: 1.0 / len(descs) for k in descs}


# ---------------------------------------------------------------------------------------- scales
def test_scale_property_holds():
    d = planted_descriptors(800, dims=(16, 6), n_classes=4, n_novel=1, seed=1)
    alphas = compute_scales(d["descs"], d["confident"], d["labels"])
    sel = np.flatnonzero(d["confident"] & (d["labels"] > 0))
    lab = d["labels"][sel]
    same = np.triu(lab[:, None] == lab[None, :], 1)
    for k, x in d["descs"].items():
        xs = x[sel].astype(np.float64)
        dist = np.linalg.norm(xs[:, None] - xs[None], axis=-1)[same]
        frac = float((alphas[k] * dist < 1).mean())
        assert abs(frac - 0.9) < 0.005, (k, frac)


def test_scales_subsampled_pairs_deterministic_and_close():
    d = planted_descriptors(1500, dims=(16,), n_classes=3, n_novel=0, seed=2)
    full = compute_scales(d["descs"], d["confident"], d["labels"])
    a = compute_scales(d["descs"], d["confident"], d["labels"], max_pairs=20_000, seed=5)
    b = compute_scales(d["descs"], d["confident"], d["labels"], max_pairs=20_000, seed=5)
    assert a == b
    k = next(iter(full))
    assert abs(a[k] / full[k] - 1) < 0.02


def test_scales_too_few_pairs():
    d = planted_descriptors(50, dims=(4,), n_classes=3, n_novel=0, seed=0)
    conf = np.zeros(50, bool)
    conf[:3] = True
    labels = d["labels"].copy()
    labels[:3] = [1, 2, 3]  # three confident samples, all different classes -> no same-class pair
    with pytest.raises(ClusteringInputError, match="too few confident same-class"):
        compute_scales(d["descs"], conf, labels)


# ---------------------------------------------------------------------------------------- distances
def test_fused_distance_pairwise_matches_definition():
    rng = np.random.default_rng(0)
    a = {"x": rng.normal(size=(30, 5)).astype(np.float32), "y": rng.normal(size=(30, 3)).astype(np.float32)}
    f = FusedDistance({"x": 2.0, "y": 0.5}, {"x": 0.25, "y": 0.75})
    ref = sum(f.coefficients[k] * np.linalg.norm(a[k][:, None].astype(float) - a[k][None], axis=-1) for k in a)
    d = f.pairwise(a)
    assert np.allclose(d, ref, atol=1e-9)
    assert np.array_equal(d, d.T) and np.all(np.diag(d) == 0)
    b = {k: v[:7] for k, v in a.items()}
    assert np.allclose(f.pairwise(a, b), ref[:, :7], atol=1e-9)
    with pytest.raises(ClusteringInputError, match="sum to 1"):
        FusedDistance({"x": 1.0, "y": 1.0}, {"x": 0.5, "y": 0.6})
    with pytest.raises(ClusteringInputError, match="different descriptors"):
        FusedDistance({"x": 1.0}, {"y": 1.0})


def test_simplex_parameterisation_always_valid():
    rng = np.random.default_rng(0)
    for k in (2, 3, 5):
        pts = np.vstack([rng.random((500, k - 1)), np.zeros((1, k - 1)), np.ones((1, k - 1))])
        ws = np.array([simplex_from_unit(u) for u in pts])
        assert np.all(ws >= 0) and np.allclose(ws.sum(1), 1)
        # bijective inside the box
        u = rng.random(k - 1) * 0.98 + 0.01
        assert np.allclose(unit_from_simplex(simplex_from_unit(u)), u)
        # uniform u -> uniform on the simplex: mean weight 1/k
        assert np.allclose(ws[:-2].mean(0), 1 / k, atol=0.04)


# ---------------------------------------------------------------------------------------- HDBSCAN
def test_planted_clusters_recovered(planted):
    d = planted
    alphas = compute_scales(d["descs"], d["confident"], d["labels"])
    lab = cluster_once(d["descs"], alphas, _uniform(d["descs"]), min_cluster_size=15, min_samples=3)
    assert v_measure_score(d["truth"], lab) >= 0.9


def test_fast_path_equals_plain_hdbscan_on_complete_graph():
    """k >= n - 1: the fast path builds the same MR graph as hdbscan(metric='precomputed')."""
    cases = 0
    for seed in range(3):
        d = planted_descriptors(300, dims=(12, 5, 4), n_classes=4, n_novel=1, noise_fraction=0.1, seed=seed)
        if seed == 2:  # exact duplicates -> zero distances and infinite lambdas
            for k in d["descs"]:
                d["descs"][k][:20] = d["descs"][k][0]
        alphas = compute_scales(d["descs"], d["confident"], d["labels"])
        graph = FusedGraph(d["descs"], alphas, n_neighbors=None)
        assert graph.complete
        rng = np.random.default_rng(seed)
        for mcs, ms in [(2, 1), (5, 5), (12, 3), (40, 2)]:
            w = dict(zip(d["descs"], rng.dirichlet(np.ones(3))))
            fast = graph.cluster(w, mcs, ms)
            plain = plain_hdbscan(d["descs"], FusedDistance(alphas, w), mcs, ms)
            assert same_partition(fast, plain), (seed, mcs, ms)
            # Kruskal on the same complete graph: equal up to the order of tied MST edges
            kruskal = FusedGraph(d["descs"], alphas, n_neighbors=None, exact_ties=False).cluster(w, mcs, ms)
            assert v_measure_score(plain, kruskal) > 0.95
            cases += 1
    assert cases == 12


def test_eom_matches_hdbscan_tree_code():
    d = planted_descriptors(400, dims=(6, 3), n_classes=4, n_novel=1, noise_fraction=0.2, seed=4)
    g = FusedGraph(d["descs"], {k: 1.0 for k in d["descs"]}, n_neighbors=12)
    for ms in (1, 4):
        slt = g.single_linkage(np.array([0.3, 0.7]), ms)
        for mcs in (2, 3, 8, 25, 90):
            assert same_partition(eom_labels(slt, mcs), labels_from_tree(slt, mcs))


def test_sparse_graph_agrees_mostly_with_plain(planted):
    d = planted
    alphas = compute_scales(d["descs"], d["confident"], d["labels"])
    g = FusedGraph(d["descs"], alphas, n_neighbors=16)
    w = _uniform(d["descs"])
    agree = []
    for mcs, ms in [(5, 1), (10, 3), (20, 5)]:
        plain = plain_hdbscan(d["descs"], FusedDistance(alphas, w), mcs, ms)
        fast = g.cluster(w, mcs, ms, mst_neighbors=10)
        agree.append(v_measure_score(plain, fast))
    assert min(agree) > 0.95, agree


def test_disconnected_candidate_graph_is_linked():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(size=(60, 4)) * 0.01 + c for c in (0.0, 10.0, 20.0)]).astype(np.float32)
    g = FusedGraph({"x": x}, {"x": 1.0}, n_neighbors=5)
    assert g.n_components > 1 and g.n_link_edges > 0
    lab = g.cluster({"x": 1.0}, 10, 2)
    assert v_measure_score(np.repeat([0, 1, 2], 60), lab) > 0.99


# ---------------------------------------------------------------------------------------- objective
def test_matched_miou_noise_convention():
    labels = np.array([1, 1, 1, 1, 2, 2, 2, 2])
    mask = np.ones(8, bool)
    assert matched_miou(np.array([0, 0, 0, 0, 1, 1, 1, 1]), labels, mask) == 1.0
    # two class-1 samples are noise: class 1 IoU 2/4, class 2 IoU 1
    assert matched_miou(np.array([0, 0, -1, -1, 1, 1, 1, 1]), labels, mask) == pytest.approx(0.75)
    assert matched_miou(np.full(8, -1), labels, mask) == 0.0
    # masked-out samples do not count
    m2 = mask.copy()
    m2[2:4] = False
    assert matched_miou(np.array([0, 0, -1, -1, 1, 1, 1, 1]), labels, m2) == 1.0
    # one cluster can match only one class
    assert matched_miou(np.zeros(8, int), labels, mask) == pytest.approx(0.25)


# ---------------------------------------------------------------------------------------- search
@pytest.mark.slow
def test_search_beats_defaults_writes_trace(tmp_path, planted):
    d = planted
    csv_path = tmp_path / "trace.csv"
    steps = []
    cs = ClusterSearch(n_calls=30, seed=0, trace_csv=csv_path, progress=lambda i, n, b: steps.append((i, n, b)))
    cs.fit(d["descs"], d["confident"], d["labels"])
    default = cluster_once(d["descs"], cs.alphas_, _uniform(d["descs"]), 5, 5)
    assert cs.best_objective_ > cs.objective(default)
    assert cs.final_objective_ == pytest.approx(cs.objective(cs.labels_))
    assert cs.final_objective_ > cs.best_objective_ - 0.05
    with open(csv_path) as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 30 == len(cs.trace_)
    for col in ("min_cluster_size", "min_samples", "objective", "seconds", "n_clusters", "noise_fraction"):
        assert col in rows[0]
    ws = np.array([[r[f"w_{k}"] for k in d["descs"]] for r in cs.trace_], float)
    assert np.all(ws >= 0) and np.allclose(ws.sum(1), 1)
    assert sum(cs.weights_.values()) == pytest.approx(1)
    assert 2 <= cs.best_params_["min_cluster_size"] <= 100 and 1 <= cs.best_params_["min_samples"] <= 5
    assert [s[0] for s in steps] == list(range(1, 31))
    # deterministic with the seed
    cs2 = ClusterSearch(n_calls=30, seed=0).fit(d["descs"], d["confident"], d["labels"])
    assert [r["objective"] for r in cs2.trace_] == [r["objective"] for r in cs.trace_]
    plot_trace(cs.trace_, tmp_path / "trace.png")
    assert (tmp_path / "trace.png").stat().st_size > 1000


@pytest.mark.slow
def test_select_tolerance_keeps_the_coarsest_near_best_call(planted):
    d = planted
    plain = ClusterSearch(n_calls=30, seed=0).fit(d["descs"], d["confident"], d["labels"])
    tol = 0.05
    cs = ClusterSearch(n_calls=30, seed=0, select_tolerance=tol).fit(d["descs"], d["confident"], d["labels"])
    objs = np.array([r["objective"] for r in cs.trace_])
    assert list(objs) == [r["objective"] for r in plain.trace_]  # the search itself is unchanged
    assert plain.selected_call_ == int(np.argmax(objs))
    near = [r for r in cs.trace_ if r["objective"] >= objs.max() - tol]
    chosen = cs.trace_[cs.selected_call_]
    assert chosen["objective"] >= objs.max() - tol
    assert chosen["n_clusters"] == min(r["n_clusters"] for r in near)
    assert chosen["n_clusters"] <= plain.trace_[plain.selected_call_]["n_clusters"]
    assert cs.best_params_ == {"min_cluster_size": chosen["min_cluster_size"], "min_samples": chosen["min_samples"]}
    assert cs.best_objective_ == chosen["objective"]
    with pytest.raises(ClusteringInputError, match="select_tolerance"):
        ClusterSearch(n_calls=2, select_tolerance=-0.1).fit(d["descs"], d["confident"], d["labels"])


def test_search_all_confident_same_class():
    d = planted_descriptors(200, dims=(6,), n_classes=3, n_novel=0, seed=1)
    cs = ClusterSearch(n_calls=12, seed=0).fit(d["descs"], np.ones(200, bool), np.ones(200, int))
    assert 0 < cs.best_objective_ <= 1 and cs.labels_.shape == (200,)


def test_bad_input_errors(planted):
    d = planted
    descs, conf, lab = d["descs"], d["confident"], d["labels"]
    with pytest.raises(ClusteringInputError, match="too few samples"):
        ClusterSearch(n_calls=2).fit({k: v[:5] for k, v in descs.items()}, conf[:5], lab[:5])
    bad = {k: v.copy() for k, v in descs.items()}
    first = next(iter(bad))
    bad[first][3, 0] = np.nan
    with pytest.raises(ClusteringInputError, match="NaN"):
        ClusterSearch(n_calls=2).fit(bad, conf, lab)
    short = dict(descs)
    short[first] = descs[first][:-1]
    with pytest.raises(ClusteringInputError, match="mismatched lengths"):
        ClusterSearch(n_calls=2).fit(short, conf, lab)
    with pytest.raises(ClusteringInputError, match="mismatched lengths"):
        ClusterSearch(n_calls=2).fit(descs, conf[:-1], lab)
    with pytest.raises(ClusteringInputError, match="no confident"):
        ClusterSearch(n_calls=2).fit(descs, np.zeros_like(conf), lab)
    with pytest.raises(ClusteringInputError, match="non-empty"):
        ClusterSearch(n_calls=2).fit({}, conf, lab)


# ---------------------------------------------------------------------------------------- assignment
def test_assign_nearest_equals_brute_force():
    rng = np.random.default_rng(0)
    samples = {"a": rng.normal(size=(700, 9)).astype(np.float32), "b": rng.normal(size=(700, 4)).astype(np.float32)}
    query = {"a": rng.normal(size=(333, 9)).astype(np.float32), "b": rng.normal(size=(333, 4)).astype(np.float32)}
    slab = rng.integers(-1, 6, 700)
    alphas, weights = {"a": 0.7, "b": 1.9}, {"a": 0.4, "b": 0.6}
    ref_d = sum(alphas[k] * weights[k] * np.linalg.norm(query[k][:, None].astype(float) - samples[k][None], axis=-1)
                for k in samples)
    ref = slab[np.argmin(ref_d, 1)]
    for dtype in (np.float64, np.float32):
        got = assign_nearest(query, samples, slab, weights, alphas, batch=50, max_block_elems=50 * 128, dtype=dtype)
        assert np.array_equal(got, ref), dtype
    ref_nn = slab[slab >= 0][np.argmin(ref_d[:, slab >= 0], 1)]
    got = assign_nearest(query, samples, slab, weights, alphas, include_noise=False, dtype=np.float64)
    assert np.array_equal(got, ref_nn) and (got >= 0).all()
    with pytest.raises(ClusteringInputError, match="mismatched lengths"):
        assign_nearest(query, samples, slab[:-1], weights, alphas)
