"""Checkpoint manifests: what made a model, how well it did, and the hash that proves the file intact.

A manifest ``<name>.manifest.json`` sits beside a checkpoint ``<name>.pt``. The shipped default base
model carries one (recipe, seed, code commit, CPU, precision, training time, val mIoU, AUROC,
calibrated delta, sha256); :func:`verify` runs on every load of a checkpoint that has one, so a
damaged or replaced file is refused with a clear message instead of giving wrong answers.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import subprocess
import time
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from scim_ros.data import atomic
from scim_ros.errors import ManifestError

SHIPPED_MODEL_FILE = "base_resnet18_v3plus.pt"
SUFFIX = ".manifest.json"


def shipped_model_path() -> Path:
    """The default base model shipped in the package (``scim_ros/models``), wherever it is installed."""
    return Path(str(resources.files("scim_ros.models").joinpath(SHIPPED_MODEL_FILE)))


def manifest_path(checkpoint: str | os.PathLike[str]) -> Path:
    p = Path(checkpoint)
    return p.with_name(p.stem + SUFFIX)


def sha256(path: str | os.PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read(checkpoint: str | os.PathLike[str]) -> dict[str, Any] | None:
    """The manifest beside ``checkpoint``, or None when there is none."""
    mp = manifest_path(checkpoint)
    if not mp.is_file():
        return None
    try:
        m = json.loads(mp.read_text())
    except (OSError, ValueError) as e:
        raise ManifestError(f"manifest {mp} cannot be read: {e}") from e
    if not isinstance(m, dict) or not isinstance(m.get("sha256"), str):
        raise ManifestError(f"manifest {mp} has no sha256")
    return m


def verify(checkpoint: str | os.PathLike[str]) -> dict[str, Any] | None:
    """Check ``checkpoint`` against its manifest (None: it has none). Raises :class:`ManifestError`."""
    m = read(checkpoint)
    if m is None:
        return None
    got = sha256(checkpoint)
    if got != m["sha256"]:
        size = Path(checkpoint).stat().st_size
        raise ManifestError(
            f"checkpoint {checkpoint} is damaged: its sha256 {got[:12]}... ({size} bytes) does not match "
            f"{manifest_path(checkpoint).name} ({m['sha256'][:12]}..., {m.get('bytes', '?')} bytes); restore it "
            "(git checkout / reinstall the package) or retrain it with `scim pretrain`")
    return m


def code_commit(where: str | os.PathLike[str] | None = None) -> str:
    """The git commit of the source tree (``+dirty`` with uncommitted changes), or ``unknown``."""
    cwd = str(where or Path(__file__).resolve().parent)
    try:
        rev = subprocess.run(["git", "rev-parse", "HEAD"], cwd=cwd, capture_output=True, text=True, timeout=10)
        if rev.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=cwd,
                               capture_output=True, text=True, timeout=10)
        return rev.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def from_meta(checkpoint: str | os.PathLike[str], meta: Mapping[str, Any]) -> dict[str, Any]:
    """The manifest of a freshly trained base model, from its checkpoint meta."""
    tr, unc = meta.get("train", {}), meta.get("uncertainty", {})
    val = tr.get("val", {})
    cfg = tr.get("config", {})
    return {
        "file": Path(checkpoint).name,
        "sha256": sha256(checkpoint),
        "bytes": Path(checkpoint).stat().st_size,
        "recipe": cfg.get("name"),
        "config": cfg,
        "seed": tr.get("seed"),
        "code_commit": code_commit(),
        "cpu": tr.get("cpu"),
        "precision": tr.get("precision"),
        "torch": tr.get("torch"),
        "threads": tr.get("threads"),
        "train_time_s": tr.get("train_time_s"),
        "data_time_s": tr.get("data_time_s"),
        "it_per_s": tr.get("it_per_s"),
        "val_miou": val.get("miou"),
        "val_auroc": val.get("auroc_sml"),
        "delta": unc.get("delta"),
        "val_data": unc.get("calibration_data"),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }


def write(checkpoint: str | os.PathLike[str], manifest: Mapping[str, Any]) -> Path:
    """Write the manifest beside ``checkpoint`` atomically."""
    return atomic.atomic_write_text(manifest_path(checkpoint), json.dumps(dict(manifest), indent=1) + "\n")


def remove(checkpoint: str | os.PathLike[str]) -> None:
    """Drop the manifest beside ``checkpoint`` (before the checkpoint is rewritten: no stale hash)."""
    with contextlib.suppress(FileNotFoundError):
        manifest_path(checkpoint).unlink()
