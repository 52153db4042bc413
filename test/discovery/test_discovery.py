"""Discovery end to end: samples -> descriptors -> GP/HDBSCAN search -> dense assignment -> pseudo-labels."""

from __future__ import annotations

import csv
import json
from types import SimpleNamespace

import numpy as np
import pytest

from scim_ros.discovery import pipeline as dc
from scim_ros.discovery import samples as sm

TV = 25


# ------------------------------------------------------------------------------------------------
# hand-made records (no map): three column regions aligned with the feature cells
# ------------------------------------------------------------------------------------------------




FAST = dict(frame_step=2, samples_per_frame=30, descriptors=("segmentation", "visual"), n_calls=12, delta=1.0,
            min_novel_pixels=50, seed=0)


def test_fake_scene_finds_the_object_as_novel_and_writes_outputs(fake_records, tmp_path):
    recs = fake_records()
    events = []
    res = dc.run_discovery(recs, None, dc.DiscoveryConfig(**FAST), progress=events.append, out_dir=tmp_path)
    assert len(res.pseudolabels) == len(recs) == len(res.clusters)
    assert res.pseudolabels[0].dtype == np.uint16 and res.clusters[0].dtype == np.int32
    novel = [k for k, v in res.classes.items() if v["kind"] == "novel"]
    assert novel == [41]
    P = np.stack(res.pseudolabels)
    # confident wall / floor keep the rendered class, the unsure object becomes c1
    assert np.all(P[:, :, :16] == 1) and np.all(P[:, :, 16:32] == 2) and np.all(P[:, :, 32:] == 41)
    assert res.classes[41]["pixels"] == int((P == 41).sum())
    assert res.classes[1]["kind"] == "known" and res.classes[1]["clusters"]
    json.loads(res.classes_json())
    # outputs
    rows = list(csv.DictReader(open(tmp_path / "trace.csv")))
    assert len(rows) == FAST["n_calls"] and "objective" in rows[0]
    assert (tmp_path / "trace.png").stat().st_size > 0
    summary = json.loads((tmp_path / "discovery.json").read_text())
    assert summary["classes"]["41"]["name"] == "c1" and summary["config"]["n_calls"] == FAST["n_calls"]
    assert set(res.weights) == {"segmentation", "visual"} and abs(sum(res.weights.values()) - 1) < 1e-6
    stages = [e["stage"] for e in events]
    for s in ("sampling", "descriptors", "search", "assignment", "pseudolabels"):
        assert s in stages
    assert set(res.timings) >= {"sampling", "descriptors", "search", "assignment", "pseudolabels"}


def test_discovery_is_deterministic(fake_records):
    a = dc.run_discovery(fake_records(), None, dc.DiscoveryConfig(**FAST))
    b = dc.run_discovery(fake_records(), None, dc.DiscoveryConfig(**FAST))
    assert a.params == b.params and a.weights == b.weights
    for x, y in zip(a.pseudolabels, b.pseudolabels):
        np.testing.assert_array_equal(x, y)


def test_nothing_uncertain_gives_zero_novel_classes(fake_records):
    res = dc.run_discovery(fake_records(novel=False), None, dc.DiscoveryConfig(**FAST))
    assert res.n_novel == 0
    assert all(v["kind"] == "known" for v in res.classes.values())
    P = np.stack(res.pseudolabels)
    np.testing.assert_array_equal(P, np.stack([r.rendering.labels for r in fake_records(novel=False)]))


def test_bad_input_errors(fake_records):
    cfg = dc.DiscoveryConfig(**FAST)
    with pytest.raises(dc.DiscoveryError, match="no frame records"):
        dc.run_discovery([], None, cfg)
    with pytest.raises(dc.DiscoveryError, match="too few samples"):
        dc.run_discovery(fake_records(n=1), None, dc.DiscoveryConfig(**{**FAST, "samples_per_frame": 5}))
    with pytest.raises(dc.DiscoveryError, match="delta is required"):
        dc.run_discovery(fake_records(), None, dc.DiscoveryConfig(**{**FAST, "delta": None}))
    recs = fake_records()
    recs[0].features[:, 1, 1] = np.nan
    with pytest.raises(ValueError, match="'segmentation'"):
        dc.run_discovery(recs, None, cfg)
    recs = fake_records()
    recs[3].rendering = None
    with pytest.raises(dc.DiscoveryError, match="frame 3 has no rendering"):
        dc.run_discovery(recs, None, cfg)
    recs = fake_records()
    recs[2].rendering.labels = recs[2].rendering.labels[:5]
    with pytest.raises(dc.DiscoveryError, match="rendering.labels"):
        dc.run_discovery(recs, None, cfg)
    with pytest.raises(dc.DiscoveryError, match="no sample is confident"):
        dc.run_discovery(fake_records(), None, dc.DiscoveryConfig(**{**FAST, "delta": -1.0}))
    with pytest.raises(ValueError, match="unknown descriptor"):
        dc.run_discovery(fake_records(), None, dc.DiscoveryConfig(**{**FAST, "descriptors": ("sift",)}))


def test_frames_without_features_use_features_fn(fake_records):
    recs = fake_records()
    stored = {r.index: r.features for r in recs}
    for r in recs[1::2]:
        r.features = None  # the segmentation node published features on every other frame only
    with pytest.raises(ValueError, match="no features"):
        dc.run_discovery(recs, None, dc.DiscoveryConfig(**{**FAST, "frame_step": 1}))
    res = dc.run_discovery(recs, None, dc.DiscoveryConfig(**{**FAST, "frame_step": 1}),
                           features_fn=lambda r: stored[r.index])
    # only the frames with features are sampled; every frame is labelled
    assert set(np.unique(res.samples.frame)) == {r.index for r in recs[0::2]}
    assert all((p == 41).any() for p in res.pseudolabels)


def test_config_round_trip():
    cfg = dc.DiscoveryConfig(**FAST)
    again = dc.DiscoveryConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg
    with pytest.raises(dc.DiscoveryError, match="unknown discovery parameter"):
        dc.DiscoveryConfig.from_dict({"bogus": 1})


# ------------------------------------------------------------------------------------------------
# synthetic scene through the real map
# ------------------------------------------------------------------------------------------------



def gt_predict_fn(F: int = 32, seed: int = 0, confuse: int = 1):
    """The television predicted as wall, uncertain (see experiment.oracle_predict_fn)."""
    from scim_ros.experiments.reporting import oracle_predict_fn

    return oracle_predict_fn(TV, F, seed, confuse)


@pytest.fixture(scope="module")
def synth_scene():
    from scim_ros.data.scene import Scene
    from scim_ros.mapping.semantic_map import SemanticMap
    from scim_ros.synth.cache import cached_scene

    path = cached_scene(seed=1, novel=("television",), n_frames=30, width=160, height=120, trajectories=1)[0]
    frames = list(Scene.open(path).frames())
    smap = SemanticMap(voxel_size=0.05, o3d_threads=2, torch_threads=2)
    recs = dc.build_records(frames, None, smap, feature_step=1, predict_fn=gt_predict_fn())
    return frames, recs, smap.surface()


def _iou(P: np.ndarray, G: np.ndarray, k: int, c: int) -> float:
    return float(((P == k) & (G == c)).sum() / max(1, ((P == k) | (G == c)).sum()))


@pytest.mark.slow
def test_synthetic_scene_television_becomes_a_novel_class(synth_scene, tmp_path):
    frames, recs, surface = synth_scene
    assert all(r.rendering is not None and r.features is not None for r in recs)
    cfg = dc.DiscoveryConfig(frame_step=2, samples_per_frame=100, n_calls=30, delta=0.0, min_novel_pixels=200)
    res = dc.run_discovery(recs, surface, cfg, out_dir=tmp_path)
    G = np.stack([f.labels for f in frames])
    P = np.stack(res.pseudolabels)
    ious = {k: _iou(P, G, k, TV) for k, v in res.classes.items() if v["kind"] == "novel"}
    assert ious, f"no novel class found: {res.classes}"
    assert max(ious.values()) >= 0.5, ious
    # known classes stay known: the wall keeps its id
    assert res.classes[1]["kind"] == "known"
    assert set(res.weights) == {"segmentation", "geometric", "visual"}


@pytest.mark.slow
def test_synthetic_scene_without_uncertainty_has_no_novel_class(synth_scene):
    frames, recs, surface = synth_scene
    calm = []
    for r in recs:
        rr = r.rendering
        unc = np.where(np.isfinite(rr.uncertainty), -3.0, np.nan).astype(np.float32)
        calm.append(sm.FrameRecord(r.index, r.stamp_ns, r.color, r.pose, r.K,
                                   SimpleNamespace(depth=rr.depth, labels=rr.labels, uncertainty=unc,
                                                   voxel_ids=rr.voxel_ids),
                                   r.pred_labels, r.entropy, r.features))
    cfg = dc.DiscoveryConfig(frame_step=3, samples_per_frame=60, n_calls=10, delta=0.0)
    res = dc.run_discovery(calm, surface, cfg)
    assert res.n_novel == 0
    P = np.stack(res.pseudolabels)
    np.testing.assert_array_equal(P, np.stack([r.rendering.labels for r in calm]))


# ------------------------------------------------------------------------------------------------
# scim discover on a bag
# ------------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_discover_command_on_a_bag(tmp_path):
    import torch

    from scim_ros.cli import discover
    from scim_ros.data import conversions as cv
    from scim_ros.data.bag import bag_info, convert_scene, read_messages
    from scim_ros.perception import segmentation as seg
    from scim_ros.synth.cache import cached_scene

    scene = cached_scene(seed=1, novel=("television",), n_frames=30, width=160, height=120, trajectories=1)[0]
    bag = tmp_path / "bag"
    convert_scene(scene, bag, max_frames=6)
    torch.manual_seed(0)
    model = seg.build_default_model(40)
    ckpt = seg.save_checkpoint(tmp_path / "random.pt", model, seg.model_meta(model))
    out = tmp_path / "out"
    # a random network has no calibrated delta: without --delta the command refuses to guess
    assert discover.main([str(bag), "--model", str(ckpt), "-o", str(out), "--quiet"]) == 1
    # everything confident (huge delta): plumbing only, pseudo-labels = rendered classes, no novel class
    argv = [str(bag), "--model", str(ckpt), "-o", str(out), "--delta", "1e9", "--n-calls", "4", "--frame-step", "2",
            "--samples-per-frame", "60", "--voxel-size", "0.05", "--threads", "2", "--keep-features", "sampled",
            "--quiet"]
    assert discover.main(argv) == 0
    pngs = sorted((out / "pseudolabels").glob("*.png"))
    assert len(pngs) == 6
    classes = json.loads((out / "classes.json").read_text())
    assert classes and all(v["kind"] == "known" for v in classes.values())
    for name in ("trace.csv", "trace.png", "discovery.json"):
        assert (out / name).is_file()
    info = bag_info(out / "pseudolabels_bag")
    assert info.topics["/scim/pseudolabels"][1] == 6 and info.topics["/camera/color/image_raw"][1] == 6
    assert info.topics["/scim/pseudolabels/classes"][1] == 1
    stamps_in = [cv.stamp_to_ns(m.header.stamp) for _, _, _, m in read_messages(bag, ["/camera/color/image_raw"])]
    got = {}
    for _, _, _, m in read_messages(out / "pseudolabels_bag", ["/scim/pseudolabels"]):
        assert m.encoding == "mono16" and m.header.frame_id == "camera_color_optical_frame"
        got[cv.stamp_to_ns(m.header.stamp)] = cv.image_to_numpy(m)
    assert sorted(got) == sorted(stamps_in)
    s0 = stamps_in[0]
    np.testing.assert_array_equal(got[s0], dc.read_pseudolabel_png(out / "pseudolabels" / f"{s0}.png"))
    # a second run refuses to overwrite the bag without --force
    assert discover.main(argv) == 1


# ------------------------------------------------------------------------------------------------
# frames from a bag: drops counted by reason, duplicate stamps, frames without depth
# ------------------------------------------------------------------------------------------------

def _plain_frames(n: int, H: int = 24, W: int = 32) -> list[dict]:
    rng = np.random.default_rng(0)
    return [{"stamp_ns": 10**9 + 10**6 * i, "color": rng.integers(0, 255, (H, W, 3), dtype=np.uint8),
             "depth": np.full((H, W), 2.0, np.float32), "K": np.array([[30.0, 0, W / 2], [0, 30.0, H / 2], [0, 0, 1]]),
             "pose": np.eye(4)} for i in range(n)]


def test_bag_frames_keeps_the_first_of_a_stamp_and_counts_drops_by_reason(tmp_path):
    from builders import camera_bag

    frames = _plain_frames(7)
    frames[1]["pose_raw"] = [0, 0, 0, 0, 0, 0, float("nan")]
    frames[2]["pose_raw"] = [0, 0, 0, 0.5, 0, 0, 0.5]                   # quaternion of norm 0.71
    frames[4]["depth"] = np.full((12, 16), 2.0, np.float32)              # depth of another size
    frames[5]["K"] = np.zeros((3, 3))                                    # camera info with zero intrinsics
    dups = [{**frames[0], "bag_ns": frames[0]["stamp_ns"] + k, "color": 255 - frames[0]["color"]} for k in (1, 2, 3)]
    bag = camera_bag(tmp_path / "bag", frames[:1] + dups + frames[1:])
    stats: dict[str, int] = {}
    got = list(dc.bag_frames(bag, stats=stats))
    assert [f.stamp_ns for f in got] == [frames[0]["stamp_ns"], frames[3]["stamp_ns"], frames[6]["stamp_ns"]]
    np.testing.assert_array_equal(got[0].color, frames[0]["color"])     # the first frame of the stamp
    assert {k: v for k, v in stats.items() if v} == {"duplicate_stamp": 3, "bad_pose": 2, "size_mismatch": 1,
                                                     "bad_camera_info": 1}
    assert "3 duplicate_stamp (an earlier frame has the same header stamp" in dc.describe_drops(stats)
    assert [f.index for f in dc.bag_frames(bag, max_frames=2)] == [0, 1]
    with pytest.raises(dc.DiscoveryError, match="max_frames must be >= 1"):
        list(dc.bag_frames(bag, max_frames=0))


def test_build_records_skips_and_counts_or_names_a_frame_without_valid_depth():
    from scim_ros.errors import NoValidDepthError
    from scim_ros.mapping.semantic_map import SemanticMap

    frames = [dc.SimpleFrame(index=i, stamp_ns=1000 * i, color=f["color"], depth=f["depth"], pose=f["pose"], K=f["K"])
              for i, f in enumerate(_plain_frames(3))]
    frames[1].depth = np.zeros_like(frames[1].depth)

    def predict(batch):
        n, (H, W) = len(batch), batch[0].depth.shape
        return SimpleNamespace(labels=np.ones((n, H, W), np.uint16), uncertainty=np.zeros((n, H, W), np.float32),
                               features=np.zeros((n, 4, H // 8, W // 8), np.float32),
                               entropy=np.zeros((n, H, W), np.float32))

    skipped: dict[str, int] = {}
    recs = dc.build_records(frames, None, SemanticMap(voxel_size=0.1), predict_fn=predict, skipped=skipped)
    assert [r.index for r in recs] == [0, 2] and skipped == {"no_valid_depth": 1}
    with pytest.raises(NoValidDepthError, match=r"frame 1 \(stamp 1000\): depth frame has no valid depth"):
        dc.build_records(frames, None, SemanticMap(voxel_size=0.1), predict_fn=predict)
    with pytest.raises(dc.DiscoveryError, match=r"no frames to build the map from \(dropped: 1 no_valid_depth"):
        dc.build_records(frames[1:2], None, SemanticMap(voxel_size=0.1), predict_fn=predict, skipped={})


def test_write_outputs_refuses_records_with_one_stamp(make_record, tmp_path):
    recs = [make_record(0), make_record(1), make_record(2)]
    recs[2].stamp_ns = recs[0].stamp_ns
    result = SimpleNamespace(pseudolabels=[np.zeros((48, 64), np.uint16)] * 3)
    with pytest.raises(dc.DiscoveryError, match="1 of 3 records repeat the header stamp"):
        dc.write_outputs(result, recs, tmp_path / "out")
    assert not (tmp_path / "out").exists()
