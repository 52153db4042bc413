"""``tools/check_device.py``, the prepared GPU check of issue 3: its comparisons run CPU against CPU here."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import pytest
import torch

from scim_ros.perception import segmentation as seg

REPO = Path(__file__).resolve().parents[2]


def _tool():
    spec = importlib.util.spec_from_file_location("check_device", REPO / "tools" / "check_device.py")
    mod = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_cpu_self_check_passes_every_comparison(capsys: pytest.CaptureFixture[str]) -> None:
    rc = _tool().main(["--device", "cpu", "--frames", "4", "--model", str(REPO / "no-such-model.pt")])
    report = json.loads(capsys.readouterr().out)
    assert rc == 0 and report["ok"] and report["model"] == "random default model"
    assert report["segmentation"]["label_agreement"] == 1.0
    for method in ("mesh", "raycast"):
        assert report["mapping"][method]["hit_agreement"] == 1.0, method
        assert report["mapping"][method]["depth_median_abs_diff_m"] == 0.0, method
    r = report["pretrain_resume"]   # resume on one device is exact: weights and every logged loss
    assert r["max_abs_weight_diff"] == 0.0 and r["losses_whole"] == r["losses_resumed"] and len(r["losses_whole"]) == 2
    assert report["training"]["train_loss_cpu"] == report["training"]["train_loss_device"]


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present: the refusal cannot be checked")
def test_absent_device_is_refused_with_a_reason(capsys: pytest.CaptureFixture[str]) -> None:
    assert _tool().main(["--device", "cuda"]) == 2
    assert "sees no CUDA device" in capsys.readouterr().err


@pytest.mark.slow
def test_prepared_cache_runs_without_open3d(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    """The lent machines have no Open3D (its wheel is far over what a call may carry): ``--prepare`` puts the
    scenes and the model into one folder, and the check then runs every torch part and says the map was skipped."""
    tool = _tool()
    model = tmp_path / "m.pt"
    model.write_bytes(b"only copied by --prepare")
    cache = tmp_path / "devcache"
    monkeypatch.setenv("SCIM_CACHE", str(cache))  # restored afterwards; the tool sets it from --cache
    assert tool.main(["--prepare", "--cache", str(cache), "--model", str(tmp_path / "absent.pt")]) == 2
    assert "does not exist" in capsys.readouterr().err and not cache.exists()
    assert tool.main(["--prepare", "--cache", str(cache), "--model", str(model)]) == 0
    prepared = json.loads(capsys.readouterr().out)
    dest = cache / "models" / seg.DEFAULT_MODEL_FILE   # the name a run without --model reads
    assert prepared == {"carry": [str(cache)], "model": str(dest), "frames": 8}
    assert dest.read_bytes() == model.read_bytes() and len(list((cache / "synth").glob("*/COMPLETE"))) == 4
    assert tool.main(["--prepare", "--cache", str(cache), "--model", str(dest)]) == 0   # already there: kept
    capsys.readouterr()
    monkeypatch.setitem(sys.modules, "open3d.core", None)   # import open3d.core now fails
    monkeypatch.setitem(sys.modules, "open3d", None)        # and so would rendering a scene: all must be cached
    rc = tool.main(["--device", "cpu", "--frames", "4", "--cache", str(cache),
                    "--model", str(tmp_path / "no-such-model.pt")])
    report = json.loads(capsys.readouterr().out)
    assert rc == 3 and report["ok"] and report["skipped"] == ["mapping"]
    assert "open3d cannot be imported" in report["mapping"]["skipped"]
    assert report["training"]["ok"] and report["pretrain_resume"]["max_abs_weight_diff"] == 0.0
    # a scene that was not prepared cannot be rendered without Open3D: said, nothing checked
    assert tool.main(["--device", "cpu", "--frames", "9", "--cache", str(cache)]) == 2
    assert "run --prepare with the same --cache and --frames" in capsys.readouterr().err
