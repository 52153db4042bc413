"""Evaluation: locked Hungarian matching on hand-built matrices, IoU, V-measure vs scikit-learn."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment
from sklearn.metrics import v_measure_score

from scim_ros.evaluation.metrics import (
    EvaluationError,
    Evaluator,
    confusion_matrix,
    format_table,
    iou_from_matching,
    locked_hungarian,
    result_to_json,
    v_measure_from_contingency,
)


def _pixels_from_conf(conf: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth / prediction pixel lists whose contingency is ``conf``."""
    g, p = np.nonzero(conf)
    reps = conf[g, p]
    return np.repeat(g, reps), np.repeat(p, reps)


def test_all_supervised_equals_standard_confusion_matrix() -> None:
    rng = np.random.default_rng(0)
    gt = rng.integers(0, 8, size=(4, 30, 40))
    pred = np.where(rng.random(gt.shape) < 0.6, gt, rng.integers(0, 8, size=gt.shape))
    pred[gt == 0] = rng.integers(1, 8, size=int((gt == 0).sum()))   # predictions on unlabelled pixels
    ev = Evaluator(num_pred_ids=50, supervised_ids=range(1, 41))
    for g, p in zip(gt, pred):
        ev.update(g, p)
    res = ev.result(novel_class_ids=())
    conf = confusion_matrix(gt, pred, 41, 50)[1:]   # labelled rows only
    for c in range(1, 8):
        tp = conf[c - 1, c]
        expected = tp / (conf[c - 1].sum() + conf[:, c].sum() - tp)
        assert res["per_class_iou"][c] == pytest.approx(expected)
    assert res["miou"] == pytest.approx(np.mean([res["per_class_iou"][c] for c in range(1, 8)]))
    assert res["matching"] == {c: c for c in range(1, 8)}
    assert res["out_iou"] is None
    assert res["frames"] == 4


def _brute_force_best(conf: np.ndarray) -> float:
    """Best total overlap over all partial one-to-one matchings (tiny matrices only)."""
    n_gt, n_pred = conf.shape
    best = 0.0
    for k in range(0, min(n_gt, n_pred) + 1):
        for rows in itertools.combinations(range(n_gt), k):
            for cols in itertools.permutations(range(n_pred), k):
                best = max(best, float(sum(conf[r, c] for r, c in zip(rows, cols))))
    return best


@pytest.mark.parametrize("shape", [(4, 6), (5, 3), (4, 4)])
def test_no_supervised_equals_plain_hungarian(shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(sum(shape))
    n_gt, n_pred = shape
    conf = np.zeros((n_gt + 1, n_pred + 1), dtype=np.int64)   # row 0 = unlabelled, col 0 = no prediction
    conf[1:, 1:] = rng.integers(0, 50, size=shape)
    match = locked_hungarian(conf, supervised_ids=(), ignore_gt=(0,))
    r, c = linear_sum_assignment(conf[1:, 1:], maximize=True)
    plain = {int(cc) + 1: int(rr) + 1 for rr, cc in zip(r, c) if conf[rr + 1, cc + 1] > 0}
    total = sum(conf[g, p] for p, g in match.items())
    assert total == sum(conf[g, p] for p, g in plain.items())
    assert total == _brute_force_best(conf[1:, 1:])
    assert len(set(match.values())) == len(match)                # one-to-one
    assert len(match) == min(shape)                              # padding: the smaller side is fully used


def test_locked_supervised_column_cannot_match_other_class() -> None:
    # rows: gt 0 (unlabelled), 1, 2, 3 ; cols: pred 0..3 supervised, 41 novel
    conf = np.zeros((4, 45), dtype=np.int64)
    conf[1, 1] = 10
    conf[3, 1] = 90      # supervised column 1 mostly covers gt 3: it must NOT be matched to 3
    conf[2, 2] = 50
    conf[3, 41] = 20     # novel column: free to take gt 3
    conf[1, 41] = 5
    match = locked_hungarian(conf, supervised_ids=range(1, 41))
    assert match == {1: 1, 2: 2, 41: 3}
    # Unlocked, column 1 would take class 3.
    free = locked_hungarian(conf, supervised_ids=())
    assert free[1] == 3
    iou = iou_from_matching(conf, match)
    assert iou[1] == pytest.approx(10 / (15 + 90))     # column-1 pixels on gt 3 are false positives of class 1
    assert iou[3] == pytest.approx(20 / (110 + 5))     # novel column's pixels on gt 1 are false positives of 3


def test_supervised_column_left_unmatched_when_novel_is_better() -> None:
    conf = np.zeros((3, 45), dtype=np.int64)
    conf[1, 1] = 10
    conf[1, 42] = 60     # a novel column explains class 1 better than the supervised column 1
    conf[2, 2] = 30
    conf[2, 42] = 5
    match = locked_hungarian(conf, supervised_ids=range(1, 41))
    assert match == {42: 1, 2: 2}     # column 1 stays unmatched (its pixels become misses)
    iou = iou_from_matching(conf, match)
    assert iou[1] == pytest.approx(60 / (70 + 5))
    assert iou[2] == pytest.approx(30 / 35)


def test_padding_more_rows_than_columns_and_prediction_zero_never_matches() -> None:
    conf = np.zeros((6, 3), dtype=np.int64)
    conf[1:, 0] = 100    # "no prediction" column: never matched
    conf[1, 1] = 5
    conf[2, 1] = 7
    conf[4, 2] = 9
    conf[0, 2] = 1000    # unlabelled pixels do not count
    match = locked_hungarian(conf, supervised_ids=())
    assert match == {1: 2, 2: 4}
    iou = iou_from_matching(conf, match)
    assert set(iou) == {1, 2, 3, 4, 5}
    assert iou[2] == pytest.approx(7 / (107 + 5))
    assert iou[4] == pytest.approx(9 / 109)
    assert iou[1] == 0.0 and iou[3] == 0.0


def test_out_iou_and_novel_cluster_matching() -> None:
    gt = np.array([[1, 1, 25, 25], [2, 2, 25, 0]], dtype=np.uint16)
    pred = np.array([[1, 1, 41, 41], [2, 41, 41, 41]], dtype=np.uint16)
    ev = Evaluator()
    ev.update(gt, pred)
    res = ev.result(novel_class_ids=(25, 23, 27))
    assert res["matching"] == {1: 1, 2: 2, 41: 25}
    assert res["out_iou"] == pytest.approx(3 / 4)      # 3 tp, 1 fp (the gt-2 pixel), gt 0 ignored
    assert res["per_class_iou"][2] == pytest.approx(1 / 2)
    assert res["miou"] == pytest.approx((1 + 0.5 + 0.75) / 3)
    js = result_to_json(res)
    assert js["class_names"]["25"] == "television"
    assert "televisio*" in format_table({"x": res})


def test_v_measure_matches_sklearn() -> None:
    rng = np.random.default_rng(3)
    for _trial in range(5):
        gt = rng.integers(1, 6, size=500)
        pred = np.where(rng.random(500) < 0.5, gt + 40, rng.integers(0, 60, size=500))
        ev = Evaluator(num_pred_ids=100)
        ev.update(gt, pred)
        assert ev.result()["v_measure"] == pytest.approx(v_measure_score(gt, pred), abs=1e-10)
    # unlabelled pixels are left out, as for the IoUs
    gt = np.array([0, 0, 1, 1, 2, 2])
    pred = np.array([5, 6, 3, 3, 4, 3])
    ev = Evaluator(num_pred_ids=10)
    ev.update(gt, pred)
    assert ev.result()["v_measure"] == pytest.approx(v_measure_score(gt[2:], pred[2:]))
    assert v_measure_from_contingency(np.array([[5, 0], [0, 5]]))["v_measure"] == pytest.approx(1.0)
    assert v_measure_from_contingency(np.array([[5]]))["v_measure"] == pytest.approx(v_measure_score([1] * 5, [2] * 5))


def test_accumulation_equals_single_update_and_merge() -> None:
    rng = np.random.default_rng(1)
    gt = rng.integers(0, 41, size=(3, 10, 10))
    pred = rng.integers(0, 60, size=(3, 10, 10))
    a, b, c = Evaluator(), Evaluator(), Evaluator()
    for g, p in zip(gt, pred):
        a.update(g, p)
    b.update(gt, pred)
    c.update(gt[:1], pred[:1])
    d = Evaluator()
    d.update(gt[1:], pred[1:])
    c.merge(d)
    assert np.array_equal(a.conf, b.conf) and np.array_equal(a.conf, c.conf)
    assert a.result()["miou"] == pytest.approx(b.result()["miou"])


def test_bad_input_is_rejected() -> None:
    ev = Evaluator()
    with pytest.raises(EvaluationError, match="shape"):
        ev.update(np.zeros((4, 4), np.uint16), np.zeros((4, 5), np.uint16))
    with pytest.raises(EvaluationError, match="prediction ids"):
        ev.update(np.zeros((2, 2), np.uint16), np.full((2, 2), 250, np.uint16))
    with pytest.raises(EvaluationError, match="ground-truth ids"):
        ev.update(np.full((2, 2), 41, np.uint16), np.zeros((2, 2), np.uint16))
    with pytest.raises(EvaluationError, match="valid mask"):
        ev.update(np.zeros((2, 2), np.uint16), np.zeros((2, 2), np.uint16), valid=np.ones((3, 3), bool))
    res = Evaluator().result()
    assert res["per_class_iou"] == {} and res["miou"] != res["miou"]   # NaN when nothing is labelled


# ---------------------------------------------------------------------------------------------
# scim evaluate on a tiny synthetic scene
def _scene():
    from scim_ros.synth.cache import cached_scene

    return cached_scene(0, n_frames=20, width=160, height=120)[0]


def test_scim_evaluate_png_and_bag_sources(tmp_path) -> None:
    import json

    from PIL import Image

    from scim_ros.cli.main import main as scim
    from scim_ros.data import bag as bagio
    from scim_ros.data import conversions as cv
    from scim_ros.data.scene import Scene

    scene = _scene()
    frames = list(Scene.open(scene).frames())
    pred_dir = tmp_path / "pred"
    pred_dir.mkdir()
    w = bagio.BagWriter(tmp_path / "clusters").open()
    for k, fr in enumerate(frames):
        if k == 3:
            continue                                     # one frame without prediction: reported
        pred = fr.labels.copy()
        pred[pred == 25] = 41                            # the novel class is found as cluster 41
        Image.fromarray(pred.astype(np.uint16)).save(pred_dir / f"{fr.index:06d}.png")
        hdr = cv.make_header(fr.stamp_ns, "camera", backend="rosbags")
        clusters = fr.labels.astype(np.int32) - 1        # a perfect clustering, -1 = noise on unlabelled
        w.write("/scim/clusters", fr.stamp_ns, cv.numpy_to_image(clusters, "32SC1", hdr, backend="rosbags"))
    w.close()
    out = tmp_path / "res.json"
    rc = scim(["evaluate", str(scene), "--pred", f"perfect={pred_dir}",
               "--pred-bag", f"clusters={tmp_path / 'clusters'}:/scim/clusters", "--json", str(out)])
    assert rc == 0
    res = json.loads(out.read_text())["results"]
    assert res["perfect"]["miou"] == pytest.approx(1.0) and res["perfect"]["out_iou"] == pytest.approx(1.0)
    assert res["perfect"]["matching"]["41"] == 25
    assert res["perfect"]["frames_without_prediction"] == 1 and res["perfect"]["frames"] == 19
    assert res["clusters"]["unsupervised"] is True
    assert res["clusters"]["miou"] == pytest.approx(1.0) and res["clusters"]["v_measure"] == pytest.approx(1.0)
    assert res["perfect"]["novel_class_ids"] == [25]          # from scene_meta.json
    # bad input: a prediction of another size, a folder without PNGs, no source
    bad = tmp_path / "bad"
    bad.mkdir()
    Image.fromarray(np.zeros((10, 10), np.uint16)).save(bad / "0.png")
    assert scim(["evaluate", str(scene), "--pred", str(bad)]) == 1
    assert scim(["evaluate", str(scene), "--pred", str(tmp_path)]) == 1
    assert scim(["evaluate", str(scene), "--max-frames", "1", "--json", str(tmp_path / "d.json")]) == 0  # no source:
    assert set(json.loads((tmp_path / "d.json").read_text())["results"]) == {"base"}        # the default model


def test_scim_evaluate_ground_truth_from_a_bag(tmp_path) -> None:
    import json

    from scim_ros.cli.main import main as scim
    from scim_ros.data.bag import convert_scene

    bag = convert_scene(_scene(), tmp_path / "gt", max_frames=4).path
    out = tmp_path / "r.json"
    assert scim(["evaluate", str(bag), "--pred-bag", f"self={bag}:/scim/gt/labels", "--json", str(out),
                 "--ignore-gt", "1"]) == 0
    res = json.loads(out.read_text())["results"]["self"]
    assert res["frames"] == 4 and res["miou"] == pytest.approx(1.0) and "1" not in res["per_class_iou"]
    assert scim(["evaluate", str(bag), "--pred-bag", f"{bag}:/nope"]) == 1
