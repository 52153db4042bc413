"""Trainer: last-layer extension, a short fine-tuning run, resume, bag input and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from scim_ros.adaptation.training import (
    PseudoLabelDataset,
    TeacherCache,
    TrainConfig,
    Trainer,
    TrainingError,
    augment,
    extend_last_layer,
    extend_model,
    heldout_split,
    load_pseudolabel_bag,
    parse_classes,
    state_path,
    train,
)
from scim_ros.data import bag as bagio
from scim_ros.data import conversions as cv
from scim_ros.perception import segmentation as seg

TINY = dict(arch="deeplabv3plus", backbone="resnet18", num_classes=40, output_stride=16, aspp_channels=16,
            decoder_channels=16, base_width=8)


def _tiny_base(aux: bool = False, seed: int = 0) -> tuple[seg.SegmentationModel, dict]:
    torch.manual_seed(seed)
    model = seg.build_model(aux=aux, **TINY).eval()
    return model, seg.model_meta(model, input_norm={"scale": 1 / 255, "mean": [0.5] * 3, "std": [0.25] * 3})


def _frames(n: int = 12, H: int = 48, W: int = 64, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """Left half class 1 (reddish), right half class 2 (greenish), a blue square = novel 41, a 0 border."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        rgb = np.zeros((H, W, 3), np.uint8)
        lab = np.zeros((H, W), np.uint16)
        rgb[:, : W // 2] = (200, 60, 60)
        lab[:, : W // 2] = 1
        rgb[:, W // 2:] = (60, 200, 60)
        lab[:, W // 2:] = 2
        q = H // 3
        y, x = rng.integers(2, H - q - 1), rng.integers(2, W - q - 1)
        rgb[y:y + q, x:x + q] = (40, 40, 220)
        lab[y:y + q, x:x + q] = 41
        lab[:2] = 0
        rgb = np.clip(rgb.astype(int) + rng.integers(-15, 16, rgb.shape), 0, 255).astype(np.uint8)
        out.append((rgb, lab))
    return out


@pytest.mark.parametrize("aux", [False, True])
def test_extension_keeps_old_outputs_identical(aux: bool) -> None:
    model, meta = _tiny_base(aux=aux)
    x = torch.randn(2, 3, 40, 48)
    with torch.no_grad():
        before = model(x)
    model, meta2 = extend_model(model, meta, [41, 42], seed=3)
    with torch.no_grad():
        after = model(x)
    assert after["out"].shape[1] == 42 and model.config.num_classes == 42
    # The old rows of the extended layers are bit-identical copies; their outputs agree to float
    # rounding (oneDNN may block a 42-channel conv differently from a 40-channel one, so bitwise
    # equality of the *outputs* depends on the thread count and load).
    assert torch.allclose(after["out"][:, :40], before["out"], rtol=0, atol=1e-5)
    assert torch.equal(after["features"], before["features"])
    if aux:
        assert after["aux"].shape[1] == 42
        assert torch.allclose(after["aux"][:, :40], before["aux"], rtol=0, atol=1e-5)
    assert meta2["class_ids"] == list(range(1, 43)) and meta2["class_names"][-2:] == ["c1", "c2"]
    assert meta["num_classes"] == 40                               # the base meta is untouched
    new = model.get_last_layer().weight[40:]
    assert new.abs().max() > 0 and new.std() > 0                  # freshly initialised, not zero
    # seeded: the same seed gives the same new rows
    m2, _ = extend_model(_tiny_base(aux=aux)[0], meta, [41, 42], seed=3)
    assert torch.equal(m2.get_last_layer().weight, model.get_last_layer().weight)
    small = seg.build_model(**{**TINY, "num_classes": 10})
    small_meta = {**meta, "class_ids": list(range(1, 11)), "class_names": [str(i) for i in range(10)],
                  "num_classes": 10}
    with pytest.raises(TrainingError, match="known ids"):
        extend_model(small, small_meta, [12])
    assert extend_last_layer(model, 0) is model


def test_heldout_split_is_fixed_blocked_and_disjoint() -> None:
    tr, va = heldout_split(100, block=5, every=10)
    assert len(va) == 10 and set(tr).isdisjoint(va) and sorted(tr + va) == list(range(100))
    assert va == list(range(25, 30)) + list(range(75, 80))       # contiguous blocks, spread out
    assert heldout_split(100, 5, 10) == (tr, va)
    tr, va = heldout_split(12, block=5, every=10)                 # too few frames for a held-out block
    assert len(va) == 1 and len(tr) == 11
    assert heldout_split(1) == ([0], [])


def test_augment_shapes_and_label_alignment() -> None:
    rgb, lab = _frames(1)[0]
    rng = np.random.default_rng(0)
    r, t = augment(rgb, lab, rng, crop=32, brightness=0.0, hue=0.0)
    assert r.shape == (32, 32, 3) and t.shape == (32, 32)
    # without colour jitter every crop pixel keeps its (rgb, label) pair
    blue = (r[..., 2] > 150) & (r[..., 0] < 120)
    assert (t[blue] == 41).all()
    r, t = augment(rgb, lab, rng, crop=500, hue=0.1, brightness=0.3)       # crop capped to the image
    assert r.shape == rgb.shape and r.dtype == np.uint8


def test_short_training_lowers_loss_resumes_and_writes_a_loadable_checkpoint(tmp_path: Path) -> None:
    base = _tiny_base()
    data = PseudoLabelDataset(_frames(8), parse_classes({"41": {"name": "c1", "kind": "novel"}}))
    cfg = TrainConfig(epochs=2, lr=2e-3, batch_size=4, crop=32, seed=1, val_block=2, val_every=4, threads=2,
                      train_backbone=True)
    t = Trainer(base, data, tmp_path / "a.pt", cfg, progress=False, log=None)
    first = t.evaluate(t.train_idx)["loss"]
    res = t.fit()
    assert len(t.val_idx) == 2 and set(t.val_idx).isdisjoint(t.train_idx)
    # 4 Adam steps from one initialisation are too few for rounding to grow: the loss drops by 0.2-0.4 (training
    # seeds 0-5), oneDNN held to AVX with ATen's scalar kernels moves it by 0.001
    assert t.evaluate(t.train_idx)["loss"] < first
    assert res.best_epoch == int(np.nanargmax([h["val_miou"] for h in res.history])) + 1
    # the adapted checkpoint loads with the extended class table
    s = seg.load_checkpoint(res.checkpoint)
    assert s.num_classes == 41 and s.class_ids[-1] == 41 and s.class_names[-1] == "c1"
    assert s.meta["train"]["novel_ids"] == [41]
    assert state_path(res.checkpoint).is_file()

    # resume: interrupted after 1 of 2 epochs, then resumed, equals 2 epochs in one go (heads only: cheaper)
    cfg = TrainConfig(**{**cfg.__dict__, "train_backbone": False})
    ref = Trainer(base, data, tmp_path / "c.pt", cfg, progress=False, log=None)
    res = ref.fit()
    Trainer(base, data, tmp_path / "b.pt", cfg, progress=False, log=None).fit(max_epochs=1)
    t3 = Trainer(base, data, tmp_path / "b.pt", cfg, progress=False, log=None)
    assert t3.resume() and t3.epoch == 1
    res_b = t3.fit()
    assert [h["epoch"] for h in res_b.history] == [1, 2]
    assert res_b.history[-1]["train_loss"] == pytest.approx(res.history[-1]["train_loss"], rel=1e-4)
    for (k, v), v2 in zip(ref.model.state_dict().items(), t3.model.state_dict().values()):
        assert torch.allclose(v.float(), v2.float(), atol=1e-5), k
    # resuming with other data is refused
    other = PseudoLabelDataset(_frames(10))
    with pytest.raises(TrainingError, match="other data"):
        Trainer(base, other, tmp_path / "b.pt", cfg, progress=False, log=None).resume()


def _write_bag(path: Path, frames: list[tuple[np.ndarray | None, np.ndarray | None]], classes: dict | None = None,
               color_offset_ns: int = 0) -> Path:
    w = bagio.BagWriter(path).open()
    w.add_topic("/scim/pseudolabels", "sensor_msgs/msg/Image")
    w.add_topic("/camera/color/image_raw", "sensor_msgs/msg/Image")
    for i, (rgb, lab) in enumerate(frames):
        stamp = (i + 1) * 33_000_000
        if rgb is not None:
            hdr = cv.make_header(stamp + color_offset_ns, "camera", backend="rosbags")
            w.write("/camera/color/image_raw", stamp, cv.numpy_to_image(rgb, "rgb8", hdr, backend="rosbags"))
        if lab is not None:
            hdr = cv.make_header(stamp, "camera", backend="rosbags")
            w.write("/scim/pseudolabels", stamp + 1, cv.numpy_to_image(lab, "mono16", hdr, backend="rosbags"))
    if classes is not None:
        w.add_topic("/scim/pseudolabels/classes", "std_msgs/msg/String")
        w.write("/scim/pseudolabels/classes", 10**10, cv.msg_types("rosbags").String(data=json.dumps(classes)))
    return w.close()


def test_bag_input_matches_stamps_and_reports_unmatched(tmp_path: Path) -> None:
    fr = _frames(5, 24, 32)
    items: list[tuple] = [(r, t) for r, t in fr]
    items[3] = (None, fr[3][1])                                   # a pseudo-label without colour
    items.append((fr[0][0], None))                                # a colour frame without pseudo-label
    p = _write_bag(tmp_path / "pl", items, classes={"41": {"name": "c1", "kind": "novel"}, "1": {"name": "wall"}})
    ds = load_pseudolabel_bag(p)
    assert len(ds) == 4 and ds.report["unmatched_labels"] == [4 * 33_000_000]
    assert ds.report["colour_without_label"] == 1
    assert ds.classes[41]["name"] == "c1" and ds.novel_ids() == [41]
    assert np.array_equal(ds.frames[0][0], fr[0][0]) and np.array_equal(ds.frames[0][1], fr[0][1])
    # the class table may come from a classes.json beside the bag
    p2 = _write_bag(tmp_path / "pl2", fr[:2])
    (tmp_path / "pl2" / "classes.json").write_text(json.dumps({"41": "c1"}))
    assert load_pseudolabel_bag(p2).classes[41]["name"] == "c1"


def test_bad_input_gives_clear_errors(tmp_path: Path) -> None:
    fr = _frames(3, 24, 32)
    no_colour = _write_bag(tmp_path / "nocol", [(None, t) for _, t in fr])
    with pytest.raises(TrainingError, match="no colour frames"):
        load_pseudolabel_bag(no_colour)
    empty = _write_bag(tmp_path / "empty", [])
    with pytest.raises(TrainingError, match="no pseudo-labels"):
        load_pseudolabel_bag(empty)
    shifted = _write_bag(tmp_path / "shift", fr, color_offset_ns=5)
    with pytest.raises(TrainingError, match="none of the 3 pseudo-labels"):
        load_pseudolabel_bag(shifted)
    bad_size = _write_bag(tmp_path / "size", [(r, t[:-2]) for r, t in fr])
    with pytest.raises(TrainingError, match="colour frame is"):
        load_pseudolabel_bag(bad_size)
    with pytest.raises(TrainingError, match="does not exist"):
        load_pseudolabel_bag(tmp_path / "missing")
    with pytest.raises(TrainingError, match="differ in size"):
        PseudoLabelDataset([(fr[0][0], fr[0][1][:5])])
    with pytest.raises(TrainingError, match="empty"):
        PseudoLabelDataset([])
    # a checkpoint whose weights are of another architecture than its meta says
    m, meta = _tiny_base()
    ck = tmp_path / "v3.pt"
    torch.save({"state_dict": m.state_dict(), "meta": {**meta, "arch": "deeplabv3"}}, ck)
    with pytest.raises(TrainingError, match="base model"):
        train(fr, ck, tmp_path / "out.pt", TrainConfig(epochs=1), progress=False, log=None)
    # a resume state of another architecture
    good = tmp_path / "good.pt"
    seg.save_checkpoint(good, m, meta)
    t = Trainer(good, PseudoLabelDataset(fr), tmp_path / "r.pt", TrainConfig(epochs=1, crop=16), progress=False,
                log=None)
    other = seg.build_model(**{**TINY, "decoder_channels": 8})
    st = t.resume_state()
    st["model"] = other.state_dict()
    torch.save(st, state_path(tmp_path / "r.pt"))
    with pytest.raises(TrainingError, match="does not fit this model"):
        t.resume()
    # pseudo-labels with ids the model cannot output
    lab = fr[0][1].copy()
    lab[0, 0] = 300
    with pytest.raises(TrainingError, match="outside"):
        Trainer(good, PseudoLabelDataset([(fr[0][0], fr[0][1]), (fr[1][0], lab)]), tmp_path / "x.pt",
                progress=False, log=None)


def test_scim_train_and_evaluate_commands(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from scim_ros.cli.main import main as scim
    from scim_ros.synth.cache import cached_scene

    fr = _frames(6, 32, 40)
    bag = _write_bag(tmp_path / "pl", fr, classes={"41": {"name": "c1", "kind": "novel"}})
    m, meta = _tiny_base()
    base = seg.save_checkpoint(tmp_path / "base.pt", m, meta)
    out = tmp_path / "adapted.pt"
    rc = scim(["train", str(bag), "--model", str(base), "-o", str(out), "--epochs", "1", "--crop", "16",
               "--batch-size", "4", "--no-train-backbone", "--no-progress", "--threads", "2", "--distill", "0.5"])
    assert rc == 0, capsys.readouterr().err
    assert "novel classes ['41=c1']" in capsys.readouterr().out
    adapted = seg.load_checkpoint(out)
    assert adapted.class_names[-1] == "c1" and adapted.meta["train"]["config"]["distill"] == 0.5
    assert scim(["train", str(tmp_path / "nothing"), "--model", str(base), "-o", str(tmp_path / "x.pt")]) == 1
    assert "does not exist" in capsys.readouterr().err
    # never over an existing checkpoint unasked, never over the base model
    before = out.read_bytes()
    assert scim(["train", str(bag), "--model", str(base), "-o", str(out)]) == 1
    assert "exists; pass --overwrite" in capsys.readouterr().err and out.read_bytes() == before
    assert scim(["train", str(bag), "--model", str(base), "-o", str(base), "--overwrite"]) == 1
    assert "is the base model itself" in capsys.readouterr().err
    # evaluate the base and the adapted model on a tiny synthetic scene
    scene = cached_scene(0, n_frames=20, width=160, height=120)[0]
    js = tmp_path / "ev.json"
    rc = scim(["evaluate", str(scene), "--model", f"base={base}", "--model", f"adapted={out}", "--max-frames", "2",
               "--json", str(js)])
    assert rc == 0, capsys.readouterr().err
    res = json.loads(js.read_text())["results"]
    assert set(res) == {"base", "adapted"} and res["base"]["frames"] == 2
    assert 0.0 <= res["adapted"]["miou"] <= 1.0


def _distillation_run(tmp_path: Path, seed: int = 1) -> dict[str, float]:
    """A base model that learnt class 2, fine-tuned without and with ``distill`` on pseudo-labels that never
    label class 2: on the class-2 pixels, the share whose answer among the old classes is still the base model's
    (``plain`` / ``kept``), the mean KL divergence of the base model's class distribution to the adapted
    model's over the old classes (``kl_plain`` / ``kl_kept``), and how often the base model itself answers 2."""
    frames = _frames(24)
    full = PseudoLabelDataset([(r, np.where(t == 41, 0, t).astype(np.uint16)) for r, t in frames])
    cfg = dict(lr=1e-2, batch_size=4, crop=32, seed=seed, val_block=2, val_every=4, threads=2)
    base_run = Trainer(_tiny_base(), full, tmp_path / "base.pt",
                       TrainConfig(epochs=8, distill=0.0, train_backbone=True, **cfg), progress=False, log=None)
    base_run.fit()
    base = (base_run.model.eval(), base_run.meta)
    silent_data = PseudoLabelDataset([(r, np.where(t == 2, 0, t).astype(np.uint16)) for r, t in frames],
                                     parse_classes({"41": {"name": "c1", "kind": "novel"}}))
    x = seg.preprocess(np.stack([r for r, _ in frames]), base[1], torch.device("cpu"))
    silent = torch.from_numpy(np.stack([t == 2 for _, t in frames]))
    with torch.no_grad():
        base_logits = base[0](x)["out"]
    n_old = base_logits.shape[1]
    before = base_logits.argmax(1)
    out = {"base": float((before == 1)[silent].float().mean())}            # class 2 is output index 1

    for key, distill in (("plain", 0.0), ("kept", 1.0)):
        # the default fine-tuning (heads only); 24 epochs: long enough that plain fine-tuning forgets class 2
        t = Trainer(base, silent_data, tmp_path / f"d{distill}.pt", TrainConfig(epochs=24, distill=distill, **cfg),
                    progress=False, log=None)
        assert (t.teacher is None) == (distill == 0)
        t.fit()
        with torch.no_grad():
            old = t.model.eval()(x)["out"][:, :n_old]
        out[key] = float((old.argmax(1) == before)[silent].float().mean())
        kl = torch.nn.functional.kl_div(old.log_softmax(1), base_logits.softmax(1), reduction="none").sum(1)
        out[f"kl_{key}"] = float(kl[silent].mean())
    return out


@pytest.mark.slow
def test_distillation_keeps_the_base_answer_where_the_pseudolabels_are_silent(tmp_path: Path) -> None:
    """Class 2 never labelled in the pseudo-labels: with ``distill`` the model keeps the base model's answer there,
    without it the model forgets it.

    What is compared is what the loss distils: the answer and the distribution over the old classes (the novel
    output is left free on unlabelled pixels by design and takes 7-19 % of them here). Why the margins hold on
    any CPU: other float rounding makes such runs diverge as another training seed does, and over seeds 0-5
    (and with oneDNN held to AVX or SSE4.1, or ATen's scalar kernels) the base model answered 2 on 0.96-1.00
    of the pixels, distillation kept 0.97-0.99 of the answers against 0.004-0.15 without, and its KL divergence
    to the base model was 0.015-0.031 against 1.3-2.2. The base model is trained until it is confident (a flat
    distribution would leave even the distilled argmax to rounding), the fine-tuning until plain forgets.
    """
    r = _distillation_run(tmp_path)                 # measured: base 0.99, plain 0.01, kept 0.98, KL 1.30 / 0.017
    assert r["base"] > 0.8, r                       # the base model learnt class 2 where it is silent later
    assert r["kept"] > 0.9 and r["plain"] < 0.5, r
    assert r["kl_plain"] > 10 * r["kl_kept"], r
    with pytest.raises(TrainingError, match="distill"):
        TrainConfig(distill=-1.0)


def test_default_fine_tunes_the_heads_only(tmp_path: Path) -> None:
    """Beyond the paper, the default keeps the backbone's weights and BatchNorm statistics (it forgot less of the
    classes a new trajectory shows); ``train_backbone=True`` (the paper's) moves them."""
    frames = _frames(8)
    data = PseudoLabelDataset(frames, parse_classes({"41": {"name": "c1", "kind": "novel"}}))
    base = _tiny_base()
    before = {k: v.clone() for k, v in base[0].state_dict().items()}
    cfg = dict(epochs=2, lr=2e-3, batch_size=4, crop=32, seed=1, val_block=2, val_every=4, threads=2)
    assert TrainConfig().train_backbone is False

    def moved(train_backbone: bool) -> tuple[bool, bool]:
        t = Trainer(base, data, tmp_path / f"b{train_backbone}.pt", TrainConfig(train_backbone=train_backbone, **cfg),
                    progress=False, log=None)
        t.fit()
        after = t.model.state_dict()
        back = any(not torch.equal(after[k], v) for k, v in before.items() if k.startswith("backbone."))
        head = any(not torch.equal(after[k], v) for k, v in before.items()
                   if not k.startswith("backbone.") and after[k].shape == v.shape and v.is_floating_point())
        return back, head

    assert moved(False) == (False, True)
    assert moved(True) == (True, True)


def test_a_shared_teacher_cache_gives_the_same_model_in_less_work(tmp_path: Path) -> None:
    """Two methods' pseudo-labels on the same frames and seed: the second trainer takes the frozen backbone's
    output and the base model's targets from the first one's cache and ends with the same weights, bit for bit,
    as a trainer without a cache. Another base model never gets the cached entries."""
    frames = _frames(8)
    other = [(rgb, np.where(lab == 41, 0, lab).astype(np.uint16)) for rgb, lab in frames]   # another method's labels
    table = parse_classes({"41": {"name": "c1", "kind": "novel"}})
    base = _tiny_base()
    cfg = TrainConfig(epochs=2, lr=2e-3, batch_size=4, crop=32, seed=1, val_block=2, val_every=4, threads=2)

    def run(data: list, name: str, cache: TeacherCache | None, model: tuple = base) -> dict[str, torch.Tensor]:
        t = Trainer(model, PseudoLabelDataset(data, table), tmp_path / f"{name}.pt", cfg, progress=False, log=None,
                    cache=cache)
        t.fit()
        return t.model.state_dict()

    cache = TeacherCache()
    run(other, "first", cache)
    first_misses = cache.misses
    assert first_misses > 0 and cache.hits == 0
    cached = run(frames, "cached", cache)
    assert cache.misses == first_misses and cache.hits == first_misses   # every batch came from the cache
    plain = run(frames, "plain", None)
    assert all(torch.equal(cached[k], plain[k]) for k in plain)
    run(frames, "other_base", cache, _tiny_base(seed=3))
    assert cache.misses == 2 * first_misses                               # another base model: its own passes
    small = TeacherCache(max_bytes=1)
    run(frames, "tiny_cache", small)
    assert small.entries == {} and small.nbytes == 0


def test_the_loss_grid_is_a_setting(tmp_path: Path) -> None:
    """``loss_stride`` 1 computes the losses on every pixel of a crop, 4 (the default) on the decoder's 1/4 grid;
    both learn the novel square."""
    assert TrainConfig().loss_stride == 4
    with pytest.raises(TrainingError, match="loss_stride"):
        TrainConfig(loss_stride=0)
    frames = _frames(8)
    data = PseudoLabelDataset(frames, parse_classes({"41": {"name": "c1", "kind": "novel"}}))
    for stride in (1, 4):
        cfg = TrainConfig(epochs=3, lr=3e-3, batch_size=4, crop=48, seed=0, val_block=2, val_every=4, threads=2,
                          loss_stride=stride)
        t = Trainer(_tiny_base(), data, tmp_path / f"s{stride}.pt", cfg, progress=False, log=None)
        losses = [t.train_epoch() for _ in range(3)]
        assert losses[-1] < losses[0], (stride, losses)


def test_bag_with_repeated_stamps_keeps_the_first_and_counts_the_rest(tmp_path: Path) -> None:
    fr = _frames(4, 24, 32)
    p = _write_bag(tmp_path / "pl", fr)
    w = bagio.BagWriter(tmp_path / "dup").open()   # the same frames, each label and colour sent twice
    for topic, typ, stamp, raw in bagio.read_raw(p):
        for k in range(2):
            w.write_raw(topic, stamp + k, raw, typ)
    w.close()
    ds = load_pseudolabel_bag(tmp_path / "dup")
    assert len(ds) == 4 and ds.report["duplicate_labels"] == 4 and ds.report["duplicate_colour"] == 4
    assert ds.report["colour_without_label"] == 0
    np.testing.assert_array_equal(ds.frames[0][1], fr[0][1])
    with pytest.raises(TrainingError, match="max_frames must be >= 1"):
        load_pseudolabel_bag(tmp_path / "dup", max_frames=0)


def test_one_frame_is_refused_before_batchnorm_fails(tmp_path: Path) -> None:
    fr = _frames(1, 24, 32)
    with pytest.raises(TrainingError, match=r"1 pseudo-labelled frame\(s\) leave 1 to train on; BatchNorm needs"):
        Trainer(_tiny_base(), PseudoLabelDataset(fr), tmp_path / "x.pt", TrainConfig(epochs=1, crop=16),
                progress=False, log=None)
    Trainer(_tiny_base(), PseudoLabelDataset(fr), tmp_path / "x.pt", TrainConfig(epochs=1, crop=16, freeze_bn=True),
            progress=False, log=None).fit()   # frozen BatchNorm statistics: one crop is enough
    assert (tmp_path / "x.pt").is_file()
