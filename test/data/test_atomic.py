"""One atomic writer: a failed write leaves neither the target nor a temp file; a good one is 0o644."""

from __future__ import annotations

import stat

import numpy as np
import pytest

from scim_ros.data import atomic


def test_atomic_path_renames_on_success_and_cleans_up_on_failure(tmp_path):
    target = tmp_path / "sub" / "a.npz"
    with atomic.atomic_path(target, ".npz") as tmp:
        assert tmp.parent == target.parent and tmp.suffix == ".npz" and not target.exists()
        np.savez(tmp, x=np.arange(3))
    np.testing.assert_array_equal(np.load(target)["x"], np.arange(3))
    assert stat.S_IMODE(target.stat().st_mode) == atomic.FILE_MODE
    with pytest.raises(RuntimeError), atomic.atomic_path(target) as tmp:
        tmp.write_bytes(b"half")
        raise RuntimeError("killed mid-write")
    np.testing.assert_array_equal(np.load(target)["x"], np.arange(3))   # the old file is untouched
    assert sorted(p.name for p in target.parent.iterdir()) == ["a.npz"]


def test_text_bytes_png_and_figure(tmp_path):
    assert atomic.atomic_write_text(tmp_path / "t.txt", "hi").read_text() == "hi"
    assert atomic.atomic_write_bytes(tmp_path / "b.bin", b"\x00\x01").read_bytes() == b"\x00\x01"
    from PIL import Image

    labels = np.arange(12, dtype=np.uint16).reshape(3, 4) * 1000
    np.testing.assert_array_equal(np.array(Image.open(atomic.atomic_save_png(tmp_path / "l.png", labels))), labels)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1])
    out = atomic.atomic_save_figure(fig, tmp_path / "f.pdf")
    assert out.read_bytes()[:4] == b"%PDF"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["b.bin", "f.pdf", "l.png", "t.txt"]
