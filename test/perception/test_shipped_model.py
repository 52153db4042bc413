"""The default base model shipped in the package: its manifest, its hash check, its figures."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from scim_ros.adaptation import pretrain
from scim_ros.cli import pretrain as pretrain_cmd
from scim_ros.perception import manifest
from scim_ros.perception import segmentation as seg

SHIPPED = manifest.shipped_model_path()
FIELDS = ("file", "sha256", "bytes", "recipe", "config", "seed", "code_commit", "cpu", "precision", "torch",
          "train_time_s", "val_miou", "val_auroc", "delta", "val_data")


def test_shipped_model_has_a_complete_manifest() -> None:
    m = manifest.verify(SHIPPED)
    assert m is not None and all(m.get(k) is not None for k in FIELDS), [k for k in FIELDS if m.get(k) is None]
    assert m["file"] == SHIPPED.name and m["bytes"] == SHIPPED.stat().st_size <= 20 * 2 ** 20
    assert m["recipe"] == "default" and m["precision"]["requested"] == "auto"
    assert m["code_commit"] != "unknown" and not m["code_commit"].endswith("+dirty")
    # the shipped file is what the default recipe makes: `scim pretrain` reproduces it
    assert pretrain.trained_with(SHIPPED, pretrain.get_config("default"))
    meta = seg.load_checkpoint(SHIPPED).meta
    assert meta["train"]["val"]["miou"] == m["val_miou"] and meta["uncertainty"]["delta"] == m["delta"]
    assert all(v.dtype == torch.float32 for v in seg.load_checkpoint(SHIPPED).model.state_dict().values()
               if v.is_floating_point())


def test_every_default_is_the_shipped_model(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("SCIM_MODEL", raising=False)
    assert seg.default_checkpoint_path() == SHIPPED == pretrain.cached_base_model("default")
    assert pretrain.default_out(pretrain.get_config("default")) == SHIPPED
    assert pretrain.default_out(pretrain.get_config("test")) == pretrain.model_dir() / "test_resnet18w16_v3plus_v3.pt"
    monkeypatch.setenv("SCIM_MODEL", "/x/y.pt")
    assert seg.default_checkpoint_path() == Path("/x/y.pt")
    with pytest.raises(seg.CheckpointError, match=r"/x/y.pt does not exist \(\$SCIM_MODEL names it\)"):
        seg.load_checkpoint()


@pytest.mark.parametrize("damage", ["flip", "truncate"])
def test_a_damaged_checkpoint_is_refused_with_what_to_do(tmp_path: Path, damage: str) -> None:
    ckpt = tmp_path / SHIPPED.name
    shutil.copy(SHIPPED, ckpt)
    shutil.copy(manifest.manifest_path(SHIPPED), manifest.manifest_path(ckpt))
    seg.load_checkpoint(ckpt)   # intact: loads
    data = bytearray(ckpt.read_bytes())
    if damage == "flip":
        data[len(data) // 2] ^= 0xFF
    else:
        data = data[: len(data) // 3]
    ckpt.write_bytes(bytes(data))
    with pytest.raises(seg.CheckpointError, match=r"is damaged: its sha256 .* does not match .*scim pretrain"):
        seg.load_checkpoint(ckpt)
    manifest.manifest_path(ckpt).write_text("{not json")
    with pytest.raises(seg.CheckpointError, match="manifest .* cannot be read"):
        seg.load_checkpoint(ckpt)


def test_pretraining_writes_a_manifest_and_never_overwrites_unasked(tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "smoke.pt"
    assert pretrain_cmd.main(["--config", "smoke", "--out", str(out), "--no-progress"]) == 0
    m = manifest.verify(out)
    assert m is not None and m["recipe"] == "smoke" and m["precision"] == {
        "requested": "none", "amp": "none", "reason": "float32 as requested"}
    assert m["val_miou"] == seg.load_checkpoint(out).meta["train"]["val"]["miou"]
    before = out.read_bytes()
    capsys.readouterr()
    assert pretrain_cmd.main(["--config", "smoke", "--out", str(out), "--no-progress"]) == 1
    assert "exists; pass --overwrite" in capsys.readouterr().err and out.read_bytes() == before
    assert pretrain_cmd.main(["--config", "smoke", "--out", str(out), "--no-progress", "--overwrite"]) == 0
    assert manifest.verify(out)["sha256"] == manifest.sha256(out)


@pytest.mark.slow
def test_shipped_model_still_gives_its_manifest_figures() -> None:
    """On its recipe's validation scenes, regenerated here, the shipped model gives the val mIoU and AUROC its
    manifest states within 0.01: float32 inference differs between CPUs only in the last bits."""
    r = pretrain.check_checkpoint(SHIPPED, "default")
    assert r["frames"] == 32
    assert r["miou"] == pytest.approx(r["manifest_miou"], abs=0.01), json.dumps(r)
    assert r["auroc"] == pytest.approx(r["manifest_auroc"], abs=0.01), json.dumps(r)
