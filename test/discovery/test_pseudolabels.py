"""Pseudo-label rules of the paper on hand-made arrays."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scim_ros.discovery import pseudolabels as pl

NAN = np.nan


def test_contingency_counts_pixels_with_a_class_and_noise_column():
    labels = np.array([[1, 1, 2, 0]])
    clusters = np.array([[0, -1, 1, 1]])
    c = pl.contingency(labels, clusters, n_clusters=2)
    assert c.shape == (41, 3)
    assert c[1, 1] == 1 and c[1, 0] == 1  # class 1: one in cluster 0, one noise
    assert c[2, 2] == 1
    assert c[0].sum() == 0  # label 0 is not counted
    assert c.sum() == 3


def test_contingency_rejects_bad_ids():
    with pytest.raises(pl.PseudoLabelError, match="cluster ids"):
        pl.contingency(np.array([1]), np.array([5]), n_clusters=2)
    with pytest.raises(pl.PseudoLabelError, match="differ"):
        pl.contingency(np.array([1, 2]), np.array([0]), n_clusters=2)


def test_iou_counts_noise_in_the_class_total():
    # class 3: 6 pixels in cluster 0, 2 noise; cluster 0 also has 1 pixel of class 4
    c = np.zeros((41, 3), np.int64)
    c[3, 1] = 6
    c[3, 0] = 2
    c[4, 1] = 1
    iou = pl.iou_table(c)
    assert iou[3, 0] == pytest.approx(6 / (8 + 7 - 6))
    assert iou[4, 0] == pytest.approx(1 / (1 + 7 - 1))


def test_merge_needs_iou_strictly_above_half():
    c = np.zeros((41, 4), np.int64)
    c[5, 1] = 10            # cluster 0 == class 5 exactly -> IoU 1
    c[6, 2] = 5             # cluster 1: 5 of class 6, 5 of class 7 -> IoU 0.5 each (not > 0.5)
    c[7, 2] = 5
    c[6, 3] = 0
    m = pl.match_clusters(c, 0.5)
    assert m == {0: 5}


def test_select_novel_largest_first_with_cap_and_minimum():
    counts = np.array([100, 5, 50, 7, 300])
    merged = {4: 2}  # the biggest one is merged, so it is no novel class
    novel = pl.select_novel(counts, merged, max_novel=2, min_novel_pixels=6)
    assert novel == {0: 41, 2: 42}
    assert pl.select_novel(counts, merged, max_novel=10, min_novel_pixels=6) == {0: 41, 2: 42, 3: 43}
    assert pl.select_novel(counts, {}, max_novel=0) == {}


def test_pixel_rule_confident_keeps_rendered_uncertain_takes_cluster():
    labels = np.array([[1, 1, 2, 2, 0, 3]], np.uint16)
    unc = np.array([[0.1, 0.9, 0.1, 0.9, NAN, 0.9]])
    clusters = np.array([[0, 0, 1, -1, 0, 2]])
    lut = pl.cluster_label_lut(3, merged={0: 7}, novel={1: 41})  # cluster 2 dropped
    out = pl.pseudolabel_image(labels, unc, clusters, lut, delta=0.5)
    # confident -> rendered; uncertain -> merged class 7; confident 2; uncertain noise -> 0;
    # no hit -> 0; uncertain in a dropped cluster -> 0
    np.testing.assert_array_equal(out, [[1, 7, 2, 0, 0, 0]])
    assert out.dtype == np.uint16


def test_pixel_rule_uncertain_novel_and_hit_mask():
    labels = np.array([[4, 4]], np.uint16)
    unc = np.array([[0.9, 0.9]])
    clusters = np.array([[1, 1]])
    lut = pl.cluster_label_lut(2, merged={}, novel={1: 41})
    hit = np.array([[True, False]])  # second pixel: voxel id -1
    out = pl.pseudolabel_image(labels, unc, clusters, lut, delta=0.5, hit=hit)
    np.testing.assert_array_equal(out, [[41, 0]])


def test_uncertainty_equal_to_delta_is_uncertain():
    out = pl.pseudolabel_image(np.array([3]), np.array([0.5]), np.array([0]),
                               pl.cluster_label_lut(1, {}, {0: 41}), delta=0.5)
    assert out[0] == 41


def test_hit_mask():
    m = pl.hit_mask(np.array([1, 1, 0]), np.array([0.1, NAN, 0.2]), np.array([3, 4, -1]))
    np.testing.assert_array_equal(m, [True, False, False])


def _scene():
    """Two frames: class 1 (wall, confident) is cluster 0; an uncertain object (rendered as class 2) is
    cluster 1; a few uncertain wall pixels fall into cluster 0 and must become wall again."""
    f1_lab = np.array([[1, 1, 1, 1, 2, 2]], np.uint16)
    f1_unc = np.array([[0.1, 0.1, 0.1, 0.9, 0.9, 0.9]])
    f1_cl = np.array([[0, 0, 0, 0, 1, 1]])
    f2_lab = np.array([[1, 1, 2, 2, 2, 0]], np.uint16)
    f2_unc = np.array([[0.1, 0.1, 0.9, 0.9, 0.9, NAN]])
    f2_cl = np.array([[0, 0, 1, 1, -1, 0]])
    return [(f1_lab, f1_unc, f1_cl, None), (f2_lab, f2_unc, f2_cl, None)]


def test_compile_end_to_end_on_hand_made_frames():
    out, classes = pl.compile_pseudolabels(_scene(), n_clusters=2, delta=0.5)
    # cluster 0 merges into wall (IoU 6/6 = 1); cluster 1 (4 pixels of class 2 out of 5) has IoU 4/5 > .5
    # with class 2 -> merges too: a confidently mapped-but-uncertain class stays itself
    np.testing.assert_array_equal(out[0], [[1, 1, 1, 1, 2, 2]])
    np.testing.assert_array_equal(out[1], [[1, 1, 2, 2, 0, 0]])
    assert set(classes) == {1, 2}
    assert classes[1]["kind"] == "known" and classes[1]["clusters"] == [0]
    assert classes[1]["pixels"] == 6 and classes[2]["pixels"] == 4


def test_compile_novel_cluster_over_several_classes():
    # an object the map labels half as class 2 and half as class 3 -> no IoU > .5 -> novel 41
    lab = np.array([[1, 1, 2, 2, 3, 3]], np.uint16)
    unc = np.array([[0.1, 0.1, 0.9, 0.9, 0.9, 0.9]])
    cl = np.array([[0, 0, 1, 1, 1, 1]])
    out, classes = pl.compile_pseudolabels([(lab, unc, cl, None)], n_clusters=2, delta=0.5)
    np.testing.assert_array_equal(out[0], [[1, 1, 41, 41, 41, 41]])
    assert classes[41] == {"name": "c1", "kind": "novel", "cluster": 1, "pixels": 4}
    assert json.loads(pl.classes_json(classes))["41"]["name"] == "c1"


def test_nothing_uncertain_gives_no_novel_class():
    lab = np.array([[1, 1, 2, 2]], np.uint16)
    unc = np.array([[0.1, 0.1, 0.1, 0.1]])
    cl = np.array([[0, 1, 2, 3]])  # the clustering splits everything; no pixel is uncertain
    out, classes = pl.compile_pseudolabels([(lab, unc, cl, None)], n_clusters=4, delta=0.5)
    np.testing.assert_array_equal(out[0], lab)
    assert all(v["kind"] == "known" for v in classes.values())


def test_labeler_requires_fit_and_valid_delta():
    lab = pl.PseudoLabeler(n_clusters=1, delta=0.5)
    with pytest.raises(pl.PseudoLabelError, match="before fit"):
        lab.label(np.array([1]), np.array([0.1]), np.array([0]))
    with pytest.raises(pl.PseudoLabelError, match="delta"):
        pl.PseudoLabeler(n_clusters=1, delta=float("nan"))


def test_second_round_ids_continue_after_existing_novel_classes():
    # the fine-tuned model already renders c1 = 41; a new cluster over classes 2, 3 and 41 becomes 42
    lab = np.array([[1, 1, 41, 41, 2, 3]], np.uint16)
    unc = np.array([[0.1, 0.1, 0.1, 0.9, 0.9, 0.9]])
    cl = np.array([[0, 0, 2, 1, 1, 1]])
    p = pl.PseudoLabeler(n_clusters=3, delta=0.5, n_labels=42, first_novel_id=42)
    p.update(lab, unc, cl)
    p.fit()
    out = p.label(lab, unc, cl)
    np.testing.assert_array_equal(out, [[1, 1, 41, 42, 42, 42]])
    t = p.classes()
    assert t[41]["kind"] == "known" and t[42] == {"name": "c2", "kind": "novel", "cluster": 1, "pixels": 3}
    with pytest.raises(pl.PseudoLabelError, match="first_novel_id"):
        pl.PseudoLabeler(n_clusters=1, delta=0.5, n_labels=45, first_novel_id=41)


def test_keep_uncertain_novel_stops_the_merge_of_an_uncertain_cluster() -> None:
    """A novel object rendered as an absent known class (IoU > 0.5) merges under the paper's rule;
    with ``keep_uncertain_novel`` its mostly-uncertain cluster stays a novel class."""
    from scim_ros.discovery.pseudolabels import PseudoLabeler

    labels = np.full((4, 8), 1, np.uint16)
    labels[:, 4:] = 10                      # the map says "bookshelf" on the object
    clusters = np.zeros((4, 8), np.int32)
    clusters[:, 4:] = 1                     # the clustering separates the object
    unc = np.full((4, 8), -9.0)
    unc[:, 4:] = -1.0                       # ... which is uncertain (delta -5)
    unc[0, 4] = -9.0                        # a few confident pixels on it
    for keep, expect in ((None, {0: 1, 1: 10}), (0.5, {0: 1})):
        lab = PseudoLabeler(n_clusters=2, delta=-5.0, keep_uncertain_novel=keep)
        lab.update(labels, unc, clusters)
        lab.fit()
        assert lab.merged == expect
        out = lab.label(labels, unc, clusters)
        if keep is None:
            assert set(np.unique(out[:, 4:])) == {10}
        else:
            assert lab.novel == {1: 41}
            assert out[1, 5] == 41 and out[0, 4] == 10 and out[0, 0] == 1   # confident pixels keep their class
