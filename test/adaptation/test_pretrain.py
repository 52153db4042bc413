"""Base-model pretraining: targets, schedule, augmentation, exact resume, cached model + meta."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from scim_ros.adaptation import pretrain
from scim_ros.data import classes
from scim_ros.perception import segmentation as seg

TINY = pretrain.CONFIGS["smoke"]


def test_targets_ignore_novel_and_none() -> None:
    lab = np.array([[0, 1, 40, 25], [23, 27, 2, 41]], np.uint16)
    t = pretrain.labels_to_targets(lab)
    assert t.tolist() == [[255, 0, 39, 255], [255, 255, 1, 255]]


def test_novel_share_of_training_scenes() -> None:
    sets = [pretrain.novel_for_seed(s) for s in pretrain.CONFIGS["default"].train_seeds]
    assert sets == [pretrain.novel_for_seed(s) for s in pretrain.CONFIGS["default"].train_seeds]
    with_novel = [s for s in sets if s]
    assert 0.25 < len(with_novel) / len(sets) < 0.75
    assert all(set(s) <= set(classes.NOVEL_CLASS_IDS) for s in with_novel)
    seeds = range(1000, 1192)
    assert not any(pretrain.novel_for_seed(s, 0.0) for s in seeds) and all(pretrain.novel_for_seed(s, 1.0) for s in seeds)


@pytest.mark.slow
def test_training_scenes_follow_novel_share(tmp_path: Path) -> None:
    """``novel_share=0`` trains on scenes without novel objects (seed 1001 has all three at the default 0.5);
    the meta records what each scene was asked for, and a share out of range is refused before any data."""
    cut = pretrain.train(replace(TINY, iterations=2, novel_share=0.0), tmp_path / "none.pt", progress=False, log=None)
    scenes = torch.load(cut, map_location="cpu", weights_only=True)["meta"]["train"]["data"]["train"]
    assert [s["novel_requested"] for s in scenes] == [[], []]
    assert pretrain.novel_for_seed(1001) == (23, 25, 27)
    with pytest.raises(ValueError, match="novel_share"):
        pretrain.train(replace(TINY, novel_share=1.5), tmp_path / "bad.pt", progress=False, log=None)
    assert not (tmp_path / "bad.pt").exists()


def test_seeds_disjoint_from_evaluation() -> None:
    for cfg in pretrain.CONFIGS.values():
        assert min(cfg.train_seeds) >= 1000 and all(900 <= s < 1000 for s in cfg.val_seeds)


def test_poly_lr_schedule() -> None:
    f = [pretrain.poly_lr(i, 100, 10, 0.9) for i in range(101)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert all(a >= b for a, b in zip(f[10:], f[11:])) and f[100] == 0.0


def test_augment_keeps_image_and_labels_aligned() -> None:
    rgb = np.zeros((3, 48, 64, 3), np.uint8)
    rgb[:, :, :32, 0] = 220  # left: red, label 0
    rgb[:, :, 32:, 2] = 220  # right: blue, label 1
    tgt = np.zeros((3, 48, 64), np.uint8)
    tgt[:, :, 32:] = 1
    x, y = pretrain.augment_batch(rgb, tgt, (40, 30), (0.7, 1.3), torch.Generator().manual_seed(0))
    assert x.shape == (3, 3, 30, 40) and y.shape == (3, 30, 40)
    red, blue = x[:, 0], x[:, 2]
    assert ((red > blue) == (y == 0))[y != 255].float().mean() > 0.97
    x2, y2 = pretrain.augment_batch(rgb, tgt, (40, 30), (0.7, 1.3), torch.Generator().manual_seed(0))
    assert torch.equal(x, x2) and torch.equal(y, y2)
    _, yp = pretrain.augment_batch(rgb[:1], tgt[:1], (60, 60), (1.0, 1.0), torch.Generator().manual_seed(1))
    assert (yp == 255).any()  # padding beyond the frame is ignored


def train_whole_and_resumed(cfg: pretrain.PretrainConfig, tmp_path: Path) -> tuple[seg.Segmenter, seg.Segmenter]:
    """The model of one uninterrupted run and of a run stopped after iteration 2 and resumed."""
    full = pretrain.train(cfg, tmp_path / "full.pt", progress=False, log=None)
    last = pretrain.train_interrupted(cfg, tmp_path / "cut.pt", 2)
    assert last == pretrain.last_state_path(tmp_path / "cut.pt")
    assert last.is_file() and not (tmp_path / "cut.pt").exists()
    cut = pretrain.train(cfg, tmp_path / "cut.pt", resume=True, progress=False, log=None)
    return seg.load_checkpoint(full), seg.load_checkpoint(cut)


def _iterates(s: seg.Segmenter) -> list[tuple[int, float, float]]:
    """(iteration, loss, val mIoU) of every validation: the iterations after the cut come from the resumed
    run, also when the kept best state predates the cut."""
    return [(h["iteration"], h["loss"], h["miou"]) for h in s.meta["train"]["history"]]


def test_train_resume_is_exact_and_meta_complete(tmp_path: Path) -> None:
    a, b = train_whole_and_resumed(TINY, tmp_path)
    for k, v in a.model.state_dict().items():
        assert torch.equal(v, b.model.state_dict()[k]), k
    assert _iterates(a) == _iterates(b) and [i for i, _, _ in _iterates(a)] == [2, 4]
    meta = a.meta
    assert meta["arch"] == "deeplabv3plus" and meta["class_ids"] == list(range(1, 41))
    assert meta["input"]["scale"] == pytest.approx(1 / 256)
    assert np.isfinite(meta["uncertainty"]["delta"]) and meta["uncertainty"]["method"] == "sml"
    tr = meta["train"]
    assert [s["seed"] for s in tr["data"]["train"]] == [1000, 1001] and tr["data"]["train_frames"] == 6
    assert [s["seed"] for s in tr["data"]["val"]] == [900] and tr["iterations"] == 4
    assert [h["iteration"] for h in tr["history"]] == [2, 4]
    # honest timing (the CPU seconds are kept to the millisecond: 4 tiny iterations can take under 0.05 s)
    assert tr["train_cpu_s"] > 0 and tr["threads"] == 1 and len(tr["loadavg_start"]) == 3
    assert tr["val"]["miou"] == pytest.approx(max(h["miou"] for h in tr["history"]), abs=1e-3)  # best kept
    assert not pretrain.last_state_path(tmp_path / "cut.pt").exists()


def test_resume_is_exact_with_weight_average_and_bf16(tmp_path: Path) -> None:
    """EMA state, bfloat16 autocast, channels_last, the coarser loss, rare-class crops and pasted outliers:
    resumable, in the meta."""
    cfg = pretrain.get_config(TINY, ema=0.9, amp="bf16", channels_last=True, loss_stride=2, rare_crop=0.5,
                              outlier_paste=0.5)
    a, b = train_whole_and_resumed(cfg, tmp_path)
    for k, v in a.model.state_dict().items():
        assert torch.equal(v, b.model.state_dict()[k]), k
        assert v.is_contiguous(), k  # saved in the plain layout whatever the training layout
    assert _iterates(a) == _iterates(b)
    assert a.meta["train"]["config"]["ema"] == 0.9 and a.meta["train"]["config"]["amp"] == "bf16"
    plain = seg.load_checkpoint(pretrain.train(TINY, tmp_path / "plain.pt", progress=False, log=None))
    assert any(not torch.equal(v, plain.model.state_dict()[k]) for k, v in a.model.state_dict().items())
    with pytest.raises(ValueError, match="amp"):
        pretrain.train(pretrain.get_config(TINY, amp="fp16"), tmp_path / "x.pt", progress=False, log=None)
    with pytest.raises(ValueError, match="ema"):
        pretrain.train(pretrain.get_config(TINY, ema=1.0), tmp_path / "x.pt", progress=False, log=None)
    with pytest.raises(ValueError, match="loss_stride"):
        pretrain.train(pretrain.get_config(TINY, loss_stride=0), tmp_path / "x.pt", progress=False, log=None)
    with pytest.raises(ValueError, match="outlier_paste"):
        pretrain.train(pretrain.get_config(TINY, outlier_paste=1.5), tmp_path / "x.pt", progress=False, log=None)
    assert not (tmp_path / "x.pt").exists()


def test_resumed_state_goes_back_to_the_models_device(monkeypatch: pytest.MonkeyPatch) -> None:
    """States are loaded onto the CPU; the weight average must follow the model to its device (the meta
    device stands in for a GPU here), and the generator state of older runs (a bare tensor) still loads."""
    model = torch.nn.Linear(3, 2, device="meta")
    ema = pretrain.EMA(model, 0.9)
    ema.load_state_dict({"decay": 0.9, "updates": 5, "shadow": {k: torch.zeros(v.shape) for k, v in
                                                                 model.state_dict().items()}})
    assert {v.device.type for v in ema.shadow.values()} == {"meta"} and ema.updates == 5
    torch.manual_seed(1)
    st = seg.torch_rng_state()
    a = torch.rand(3)
    seg.set_torch_rng_state(st)
    assert torch.equal(torch.rand(3), a)
    seg.set_torch_rng_state(st["cpu"])
    assert torch.equal(torch.rand(3), a)
    # with CUDA in use the GPU generators travel too (dropout on a GPU draws from them)
    calls: list[object] = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_initialized", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "get_rng_state_all", lambda: ["gpu0", "gpu1"])
    monkeypatch.setattr(torch.cuda, "set_rng_state_all", calls.append)
    st = seg.torch_rng_state()
    assert st["cuda"] == ["gpu0", "gpu1"]
    seg.set_torch_rng_state(st)
    assert calls == [["gpu0"]]   # as many as this machine has


def test_pasted_outliers_are_ignored_patterned_and_reproducible() -> None:
    """Each crop (share 1) gets one patch: its targets become ignore, the mask marks exactly them, the rest of
    the crop is untouched, the patch is a pattern (not a flat colour), and the same generator seed pastes the same."""
    x = torch.full((6, 3, 48, 64), 100.0)
    y = torch.zeros((6, 48, 64), dtype=torch.long)
    x1, y1, m1 = pretrain.paste_outliers(x, y, torch.Generator().manual_seed(3), 1.0)
    x2, y2, m2 = pretrain.paste_outliers(x, y, torch.Generator().manual_seed(3), 1.0)
    assert torch.equal(x1, x2) and torch.equal(y1, y2) and torch.equal(m1, m2)
    assert torch.equal(y1 == pretrain.IGNORE_INDEX, m1) and torch.equal(y, torch.zeros_like(y))  # inputs kept
    assert torch.equal(x1.permute(1, 0, 2, 3)[:, ~m1], x.permute(1, 0, 2, 3)[:, ~m1])
    for i in range(6):
        assert 0 < int(m1[i].sum()) < 0.5 * 48 * 64
        assert float(x1[i][:, m1[i]].std(dim=1).max()) > 2  # a pattern (faint or strong), never one flat colour
    x0, y0, m0 = pretrain.paste_outliers(x, y, torch.Generator().manual_seed(3), 0.0)
    assert torch.equal(x0, x) and torch.equal(y0, y) and not m0.any()


def test_outlier_loss_pushes_the_logsumexp_under_the_margin() -> None:
    logits = torch.zeros(1, 4, 2, 2)
    logits[0, 0] = 10.0
    mask = torch.zeros(1, 2, 2, dtype=torch.bool)
    assert float(pretrain.outlier_loss(logits, mask, 4.0)) == 0.0  # no outlier pixel
    mask[0, 0, 0] = True
    z = logits.clone().requires_grad_(True)
    loss = pretrain.outlier_loss(z, mask, 4.0)
    lse = float(torch.logsumexp(logits[0, :, 0, 0], 0))
    assert float(loss) == pytest.approx((lse - 4.0) ** 2, rel=1e-5)
    loss.backward()
    assert float(z.grad[0, 0, 0, 0]) > 0 and float(z.grad[0, :, 1, 1].abs().sum()) == 0  # only masked pixels
    assert float(pretrain.outlier_loss(logits - 20.0, mask, 4.0)) == 0.0  # already under the margin


def test_rare_class_crops_hold_the_drawn_class() -> None:
    rgb = np.zeros((6, 60, 80, 3), np.uint8)
    tgt = np.zeros((6, 60, 80), np.uint8)
    for i in range(6):
        tgt[i, 5 + 8 * i, 70 - 9 * i] = 7  # one pixel of a rare class, at a different place each frame
    draw = torch.zeros(256)
    draw[0], draw[7] = 0.0, 1.0  # class 0 is never drawn
    gen = torch.Generator().manual_seed(0)
    for _ in range(5):
        _, y = pretrain.augment_batch(rgb, tgt, (24, 20), (1.0, 1.0), gen, rare_crop=1.0, class_draw=draw)
        assert all((y[i] == 7).any() for i in range(6))
    _, y = pretrain.augment_batch(rgb, tgt, (24, 20), (1.0, 1.0), torch.Generator().manual_seed(0))
    assert sum(bool((y[i] == 7).any()) for i in range(6)) < 6  # plain crops mostly miss it


def test_weight_average_follows_the_model() -> None:
    net = torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.BatchNorm1d(2))
    ema = pretrain.EMA(net, decay=0.5)
    w0 = net[0].weight.detach().clone()
    with torch.no_grad():
        net[0].weight.add_(1.0)
    net[1].num_batches_tracked += 3
    ema.update(net)  # first update: decay min(0.5, 2 / 11)
    d = 2 / 11
    assert torch.allclose(ema.shadow["0.weight"], d * w0 + (1 - d) * (w0 + 1))
    assert int(ema.shadow["1.num_batches_tracked"]) == 3  # integer buffers are copied
    avg = ema.averaged(net)
    assert torch.allclose(avg[0].weight, ema.shadow["0.weight"]) and not avg.training
    assert torch.equal(net[0].weight, w0 + 1)  # the training model is left alone


def test_cached_model_from_another_recipe_is_stale(tmp_path: Path) -> None:
    cfg = pretrain.get_config("test")

    def fake(config: dict) -> Path:
        path = tmp_path / f"m{len(list(tmp_path.iterdir()))}.pt"
        torch.save({"meta": {"train": {"config": config}}}, path)
        return path

    meta = seg.plain(cfg.to_meta())
    assert pretrain.trained_with(fake(meta), cfg)
    assert pretrain.trained_with(fake({**meta, "num_threads": 7}), cfg)  # threads: speed, not result
    older = {k: v for k, v in meta.items() if k not in ("ema", "amp", "channels_last")}
    assert pretrain.trained_with(fake(older), cfg)  # knobs added later had the default then
    assert not pretrain.trained_with(fake({**meta, "iterations": 1}), cfg)
    assert not pretrain.trained_with(fake({**meta, "ema": 0.99}), cfg)
    (tmp_path / "broken.pt").write_bytes(b"not a checkpoint")
    assert not pretrain.trained_with(tmp_path / "broken.pt", cfg)


def test_cached_test_model_loads_and_predicts() -> None:
    path = pretrain.cached_base_model("test")
    assert path == pretrain.cached_base_model("test")
    s = seg.load_checkpoint(path)
    assert s.meta["train"]["config"]["name"] == "test" and s.delta is not None
    rgb = np.zeros((1, 120, 160, 3), np.uint8)
    r = s.predict(rgb)
    assert r.labels.shape == (1, 120, 160) and r.features.shape[2:] == (15, 20)


def test_default_config_is_the_default_architecture() -> None:
    """The shipped base model must be what ``build_default_model`` builds (others load or extend it)."""
    cfg = pretrain.CONFIGS["default"]
    assert cfg.model == seg.DEFAULT_MODEL_CONFIG and cfg.file_name == seg.DEFAULT_MODEL_FILE
    assert cfg.width == 320 and cfg.height == 240  # validated at the inference resolution
    assert set(pretrain.CONFIGS) == {"default", "os16", "test", "smoke"}


def test_default_config_changes_only_its_documented_knobs_from_os16() -> None:
    """The default (val mIoU 0.606, with pasted outliers; 0.615-0.634 with 6000 iterations) is the former default
    ``os16`` but for the knobs its comment names, with as many training frames, and ``os16`` writes its own
    file, never the shipped model's."""
    o, d = pretrain.CONFIGS["os16"].to_meta(), pretrain.CONFIGS["default"].to_meta()
    changed = {k for k in d if d[k] != o[k]}
    assert changed == {"name", "train_seeds", "frames_per_scene", "iterations", "val_every", "model",
                       "loss_stride", "outlier_paste", "file_name"}
    assert d["model"] == {**o["model"], "output_stride": 32} and o["file_name"] != d["file_name"]
    assert len(o["train_seeds"]) * o["frames_per_scene"] == len(d["train_seeds"]) * d["frames_per_scene"]
    pretrain.CONFIGS["os16"].validate()
    model = seg.build_default_model(40).eval()
    with torch.inference_mode():
        out = model(torch.zeros(1, 3, 240, 320))
    assert out["out"].shape[2:] == (240, 320) and out["features"].shape[1:] == (96, 30, 40)


def test_recipe_check_ignores_labels_but_not_knobs() -> None:
    """A checkpoint of the same recipe under another config name is the same model; another knob is not (a
    cached file of an older recipe is retrained)."""
    d = seg.plain(pretrain.CONFIGS["default"].to_meta())
    assert pretrain.same_recipe({**d, "name": "other", "file_name": "other.pt", "num_threads": 1}, d)
    assert not pretrain.same_recipe(seg.plain(pretrain.CONFIGS["os16"].to_meta()), d)
    assert not pretrain.same_recipe({**d, "iterations": 5999}, d)


def test_class_weights_sqrt_inverse_frequency() -> None:
    t = np.full((4, 10, 10), pretrain.IGNORE_INDEX, np.uint8)
    t[:, :8] = 0          # 320 px of class 0
    t[:, 8, :5] = 1       # 20 px of class 1 (16x rarer)
    assert pretrain.class_weights(t, 40, "none") is None
    w = pretrain.class_weights(t, 40, "sqrt_inv").numpy()
    assert w[1] / w[0] == pytest.approx(4.0, rel=1e-5)        # sqrt(16)
    f = np.array([320, 20]) / 340
    assert float((w[:2] * f).sum()) == pytest.approx(1.0, rel=1e-5)  # mean weight 1 per labelled pixel
    assert (w[2:] == 0).all()                                   # absent classes
    with pytest.raises(ValueError, match="class_weighting"):
        pretrain.class_weights(t, 40, "inverse")
    with pytest.raises(ValueError, match="every target is ignore"):
        pretrain.class_weights(np.full((2, 2), pretrain.IGNORE_INDEX, np.uint8), 40, "sqrt_inv")


def test_pretrain_command_refuses_a_share_out_of_range(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from scim_ros.cli import pretrain as cmd

    assert cmd.main(["--config", "test", "--novel-share", "2", "--out", str(tmp_path / "m.pt"), "--no-progress"]) == 1
    assert "novel_share=2.0" in capsys.readouterr().err and not list(tmp_path.iterdir())
    assert cmd.main(["--config", "test", "--outlier-paste", "-0.5", "--out", str(tmp_path / "m.pt"), "--no-progress"]) == 1
    assert "outlier_paste=-0.5" in capsys.readouterr().err and not list(tmp_path.iterdir())


def test_scenes_generated_in_threads_are_the_same_files(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``load_frames(workers=2)`` (the training's first run) writes the same scenes as one thread."""
    import hashlib

    digests = []
    for workers in (1, 2):
        root = tmp_path / f"w{workers}"
        monkeypatch.setenv("SCIM_CACHE", str(root))
        fs = pretrain.load_frames([1000, 1001, 1002], 2, 80, 60, workers=workers)
        files = sorted(p for p in (root / "synth").rglob("*") if p.is_file() and not p.name.startswith("."))
        h = hashlib.sha1(fs.rgb.tobytes() + fs.labels.tobytes())
        for f in files:
            h.update(f.relative_to(root).as_posix().encode() + f.read_bytes())
        digests.append((len(files), h.hexdigest()))
    assert digests[0] == digests[1] and digests[0][0] > 6
