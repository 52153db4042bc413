"""Segmentation network: torchvision key layout, forward shapes, checkpoints, Segmenter."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from scim_ros.perception import segmentation as seg

FIXTURES = Path(__file__).parents[1] / "fixtures"


def _bn(prefix: str, c: int) -> list[tuple[str, list[int]]]:
    return [(f"{prefix}.weight", [c]), (f"{prefix}.bias", [c]), (f"{prefix}.running_mean", [c]),
            (f"{prefix}.running_var", [c]), (f"{prefix}.num_batches_tracked", [])]


def torchvision_keys(depth: int, num_classes: int, aux: bool) -> list[tuple[str, list[int]]]:
    """state_dict (name, shape) of torchvision ``deeplabv3_resnet{depth}``, derived from its source.

    resnet.py: conv1 7x7 64, bn1, layer1..4 of Bottleneck(conv1 1x1, bn1, conv2 3x3, bn2, conv3 1x1
    (x4), bn3, downsample.0/.1 on the first block); IntermediateLayerGetter stops at layer4 (no fc).
    deeplabv3.py: DeepLabHead = ASPP(2048, [12, 24, 36]) (convs.0 1x1, convs.1..3 atrous 3x3,
    convs.4 = pooling(AdaptiveAvgPool, conv, BN, ReLU), project conv 1280->256, BN, ReLU, Dropout),
    conv 3x3 256, BN, ReLU, conv 1x1 classes. fcn.py: FCNHead(1024) conv 3x3 256, BN, ReLU, Dropout,
    conv 1x1 classes.
    """
    blocks = {50: (3, 4, 6, 3), 101: (3, 4, 23, 3)}[depth]
    keys: list[tuple[str, list[int]]] = [("backbone.conv1.weight", [64, 3, 7, 7])] + _bn("backbone.bn1", 64)
    inplanes = 64
    for li, (planes, n) in enumerate(zip((64, 128, 256, 512), blocks), start=1):
        for b in range(n):
            p = f"backbone.layer{li}.{b}"
            keys += [(f"{p}.conv1.weight", [planes, inplanes, 1, 1])] + _bn(f"{p}.bn1", planes)
            keys += [(f"{p}.conv2.weight", [planes, planes, 3, 3])] + _bn(f"{p}.bn2", planes)
            keys += [(f"{p}.conv3.weight", [planes * 4, planes, 1, 1])] + _bn(f"{p}.bn3", planes * 4)
            if b == 0:
                keys += [(f"{p}.downsample.0.weight", [planes * 4, inplanes, 1, 1])] + _bn(f"{p}.downsample.1", planes * 4)
            inplanes = planes * 4
    a = "classifier.0"
    keys += [(f"{a}.convs.0.0.weight", [256, 2048, 1, 1])] + _bn(f"{a}.convs.0.1", 256)
    for i in (1, 2, 3):
        keys += [(f"{a}.convs.{i}.0.weight", [256, 2048, 3, 3])] + _bn(f"{a}.convs.{i}.1", 256)
    keys += [(f"{a}.convs.4.1.weight", [256, 2048, 1, 1])] + _bn(f"{a}.convs.4.2", 256)
    keys += [(f"{a}.project.0.weight", [256, 1280, 1, 1])] + _bn(f"{a}.project.1", 256)
    keys += [("classifier.1.weight", [256, 256, 3, 3])] + _bn("classifier.2", 256)
    keys += [("classifier.4.weight", [num_classes, 256, 1, 1]), ("classifier.4.bias", [num_classes])]
    if aux:
        keys += [("aux_classifier.0.weight", [256, 1024, 3, 3])] + _bn("aux_classifier.1", 256)
        keys += [("aux_classifier.4.weight", [num_classes, 256, 1, 1]), ("aux_classifier.4.bias", [num_classes])]
    return keys


def _fixture(depth: int) -> list[tuple[str, list[int]]]:
    data = json.loads((FIXTURES / f"torchvision_deeplabv3_resnet{depth}_keys.json").read_text())
    return [(k, list(s)) for k, s in data["keys"]]


def _model_keys(model: torch.nn.Module) -> list[tuple[str, list[int]]]:
    return [(k, list(v.shape)) for k, v in model.state_dict().items()]


@pytest.mark.parametrize("depth", [50, 101])
def test_fixture_is_torchvision_layout(depth: int) -> None:
    fx = _fixture(depth)
    assert fx == torchvision_keys(depth, 40, aux=True)
    names = [k for k, _ in fx]
    assert not any(".fc." in k or k.startswith("backbone.fc") for k in names)
    assert "classifier.0.project.0.weight" in names and "aux_classifier.4.bias" in names


@pytest.mark.parametrize("depth", [50, 101])
@pytest.mark.parametrize("aux", [True, False])
def test_state_dict_matches_torchvision(depth: int, aux: bool) -> None:
    fx = _fixture(depth)
    if not aux:
        fx = [(k, s) for k, s in fx if not k.startswith("aux_classifier.")]
    model = seg.build_model("deeplabv3", f"resnet{depth}", 40, aux=aux)
    assert _model_keys(model) == fx


@pytest.mark.parametrize("depth,expected", [(50, 42004074), (101, 60996202)])
def test_parameter_count_matches_torchvision_meta(depth: int, expected: int) -> None:
    # torchvision's weight meta: num_params of deeplabv3_resnet{50,101} (21 VOC classes, aux head)
    assert seg.count_parameters(seg.build_model("deeplabv3", f"resnet{depth}", 21, aux=True)) == expected


def test_dilation_output_stride_8() -> None:
    model = seg.build_model("deeplabv3", "resnet50", 5)
    l4 = model.backbone.layer4
    assert l4[0].conv2.dilation == (2, 2) and l4[1].conv2.dilation == (4, 4)
    assert model.backbone.layer3[1].conv2.dilation == (2, 2) and model.backbone.layer3[0].conv2.stride == (1, 1)
    r18 = seg.build_model("deeplabv3plus", "resnet18", 5)
    assert r18.backbone.layer4[1].conv1.dilation == (4, 4) and r18.backbone.layer3[1].conv2.dilation == (2, 2)
    aspp = model.classifier[0]
    assert [aspp.convs[i][0].dilation[0] for i in (1, 2, 3)] == [12, 24, 36]


@pytest.mark.parametrize("arch", seg.ARCHS)
def test_forward_shapes(arch: str) -> None:
    torch.manual_seed(0)
    model = seg.build_model(arch, "resnet18", 7, aux=True).eval()
    x = torch.rand(2, 3, 60, 84)
    with torch.inference_mode():
        out = model(x)
    assert out["out"].shape == (2, 7, 60, 84)
    assert out["aux"].shape == (2, 7, 60, 84)
    assert out["features"].shape == (2, model.feature_dim, 8, 11)  # ceil(60/8), ceil(84/8)
    assert model.get_last_layer().out_channels == 7


def test_features_are_pre_relu_classifier2() -> None:
    torch.manual_seed(0)
    model = seg.build_model("deeplabv3", "resnet18", 4).eval()
    captured = {}
    model.classifier[2].register_forward_hook(lambda m, i, o: captured.setdefault("f", o.clone()))
    with torch.inference_mode():
        out = model(torch.rand(1, 3, 64, 64))
    assert torch.equal(out["features"], captured["f"])
    assert (out["features"] < 0).any()  # before the ReLU


@pytest.mark.parametrize("arch", seg.ARCHS)
def test_set_last_layer_extends_classes(arch: str) -> None:
    model = seg.build_model(arch, "resnet18", 5).eval()
    old = model.get_last_layer()
    new = torch.nn.Conv2d(old.in_channels, 8, 1)
    model.set_last_layer(new)
    assert model.get_last_layer() is new and model.config.num_classes == 8
    with torch.inference_mode():
        assert model(torch.rand(1, 3, 32, 32))["out"].shape[1] == 8


def test_preprocess_uses_meta() -> None:
    rgb = np.full((2, 4, 5, 3), 128, np.uint8)
    x = seg.preprocess(rgb, {"input": seg.SCIM_INPUT})
    assert x.shape == (2, 3, 4, 5) and torch.allclose(x, torch.full_like(x, 0.5))
    y = seg.preprocess(rgb[0], {"input": {"scale": 1 / 255, "mean": [0.5, 0.5, 0.5], "std": [0.25, 0.25, 0.25]}})
    assert torch.allclose(y, torch.full_like(y, (128 / 255 - 0.5) / 0.25), atol=1e-5)
    with pytest.raises(ValueError, match="uint8"):
        seg.preprocess(rgb.astype(np.float32), {"input": seg.SCIM_INPUT})


@pytest.mark.slow
def test_bare_torchvision_state_dict_loads_strict(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = seg.build_model("deeplabv3", "resnet50", 40, aux=True)
    p = tmp_path / "tv.pth"
    torch.save(model.state_dict(), p)
    s = seg.load_checkpoint(p)
    assert s.meta["backbone"] == "resnet50" and s.meta["aux"] is True
    assert s.meta["input"]["scale"] == pytest.approx(1 / 256) and s.class_ids == list(range(1, 41))
    assert s.class_names[0] == "wall" and s.num_classes == 40
    for k, v in model.state_dict().items():
        assert torch.equal(s.model.state_dict()[k], v)


def test_mismatch_lists_differences(tmp_path: Path) -> None:
    model = seg.build_model("deeplabv3plus", "resnet18", 6)
    sd = model.state_dict()
    sd.pop("classifier.cls.bias")
    sd["extra.weight"] = torch.zeros(1)
    sd["classifier.cls.weight"] = torch.zeros(9, 3, 1, 1)
    p = tmp_path / "bad.pt"
    torch.save({"state_dict": sd, "meta": seg.model_meta(model)}, p)
    with pytest.raises(seg.CheckpointError) as e:
        seg.load_checkpoint(p)
    msg = str(e.value)
    assert "missing: classifier.cls.bias" in msg and "unexpected: extra.weight" in msg
    assert "classifier.cls.weight: expected (6, 128, 1, 1), checkpoint (9, 3, 1, 1)" in msg.replace("256", "128")


def test_missing_default_model_says_how_to_make_it(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A missing shipped model (a broken install) says how to get it back, not only that a file is missing;
    a missing $SCIM_MODEL says that the variable names it."""
    from scim_ros.perception import manifest

    monkeypatch.delenv("SCIM_MODEL", raising=False)
    monkeypatch.setattr(manifest, "shipped_model_path", lambda: tmp_path / "base.pt")
    with pytest.raises(seg.CheckpointError, match="reinstall the package.*scim pretrain --overwrite.*model_path"):
        seg.load_checkpoint()
    monkeypatch.setenv("SCIM_MODEL", str(tmp_path / "env.pt"))
    with pytest.raises(seg.CheckpointError, match=r"env.pt does not exist \(\$SCIM_MODEL names it\)"):
        seg.load_checkpoint()
    with pytest.raises(seg.CheckpointError) as e:
        seg.load_checkpoint(tmp_path / "other.pt")
    assert "does not exist" in str(e.value) and "pretrain" not in str(e.value)


def test_checkpoint_rejects_code(tmp_path: Path) -> None:
    import pickle

    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    p = tmp_path / "evil.pt"
    p.write_bytes(pickle.dumps({"state_dict": Evil(), "meta": {}}))
    with pytest.raises(seg.CheckpointError, match="weights_only"):
        seg.load_checkpoint(p)


def test_save_load_roundtrip_and_predict(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = seg.build_default_model(num_classes=3).eval()
    meta = seg.model_meta(model, class_ids=[1, 5, 41], uncertainty={"method": "sml", "delta": -2.0})
    p = seg.save_checkpoint(tmp_path / "m" / "x.pt", model, meta)
    assert p.exists() and not list(p.parent.glob("*.tmp"))
    s = seg.load_checkpoint(p)
    assert s.class_ids == [1, 5, 41] and s.class_names == ["wall", "chair", "c1"] and s.delta == -2.0
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (3, 48, 64, 3), dtype=np.uint8)
    r = s.predict(rgb, batch_size=2)
    assert r.logits.shape == (3, 3, 48, 64) and r.labels.dtype == np.uint16
    assert set(np.unique(r.labels)) <= {1, 5, 41}
    assert r.features.shape == (3, model.feature_dim, 6, 8) and r.uncertainty.shape == (3, 48, 64)
    assert r.entropy.shape == (3, 48, 64) and np.isfinite(r.uncertainty).all()
    r1 = s.predict(rgb[:1], batch_size=1)
    np.testing.assert_allclose(r1.logits[0], r.logits[0], rtol=1e-4, atol=1e-4)
    np.testing.assert_array_equal(r1.labels[0], r.labels[0])
    ids = np.array([1, 5, 41])[r.logits.argmax(1)]
    np.testing.assert_array_equal(ids, r.labels)
    # labels without uncertainty (the validations during pretraining): the same ids
    np.testing.assert_array_equal(s.predict_labels(rgb, batch_size=2), r.labels)
    with pytest.raises(ValueError, match="uint8"):
        s.predict_labels(rgb.astype(np.float32))


@pytest.mark.parametrize("value", [float("nan"), float("inf")])
def test_non_finite_weights_are_refused_naming_the_tensor(tmp_path: Path, value: float) -> None:
    torch.manual_seed(0)
    model = seg.build_model(arch="deeplabv3plus", backbone="resnet18", num_classes=3, aspp_channels=16,
                            decoder_channels=16, base_width=8).eval()
    p = seg.save_checkpoint(tmp_path / "m.pt", model, seg.model_meta(model))
    obj = torch.load(p, weights_only=True)
    names = [k for k, v in obj["state_dict"].items() if v.is_floating_point()]
    obj["state_dict"][names[5]].view(-1)[0] = value
    obj["state_dict"][names[-1]].view(-1)[0] = value          # only the first bad tensor is named
    seg.atomic_torch_save(obj, p)
    with pytest.raises(seg.CheckpointError, match=rf"{p}.*non-finite weights: {names[5]}: 1 of \d+ values NaN/inf"):
        seg.load_checkpoint(p)
    assert seg.first_nonfinite(model.state_dict()) is None


def test_default_checkpoint_path(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("SCIM_MODEL", raising=False)
    p = seg.default_checkpoint_path()
    assert p == Path(seg.__file__).resolve().parents[1] / "models" / "base_resnet18_v3plus.pt" and p.is_file()
    monkeypatch.setenv("SCIM_MODEL", "/x/y.pt")
    assert seg.default_checkpoint_path() == Path("/x/y.pt")
