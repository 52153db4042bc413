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


def _tree(folder):
    return sorted((str(p.relative_to(folder)), p.read_text() if p.is_file() else None) for p in folder.rglob("*"))


def test_staged_folder_appears_whole_or_not_at_all(tmp_path):
    out = tmp_path / "out"
    with atomic.staged_folder(out, replace=("a", "sub")) as stage:
        assert not out.exists() and stage.parent == tmp_path
        (stage / "a").write_text("1")
        (stage / "sub").mkdir()
        (stage / "sub" / "x").write_text("2")
    assert _tree(out) == [("a", "1"), ("sub", None), ("sub/x", "2")]
    assert stat.S_IMODE(out.stat().st_mode) == atomic.DIR_MODE and sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    (out / "mine").write_text("kept")
    before = _tree(out)
    # a failure leaves the folder as it was, outputs written so far included
    with pytest.raises(OSError), atomic.staged_folder(out, replace=("a", "sub")) as stage:
        (stage / "a").write_text("new")
        raise OSError(28, "No space left on device")
    assert _tree(out) == before and sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    # a success replaces the named outputs as a whole: the old sub/ goes although nothing new was written there
    with atomic.staged_folder(out, replace=("a", "sub")) as stage:
        (stage / "a").write_text("new")
    assert _tree(out) == [("a", "new"), ("mine", "kept")]


def test_staged_folder_puts_the_old_outputs_back_when_the_swap_fails(tmp_path, monkeypatch):
    out = tmp_path / "out"
    out.mkdir()
    (out / "a").write_text("old a")
    (out / "b").write_text("old b")
    real = atomic.os.replace

    def replace(src, dst):
        if str(src).endswith("b") and ".tmp-" in str(src):   # the second new output cannot be moved in
            raise OSError(5, "Input/output error")
        return real(src, dst)

    monkeypatch.setattr(atomic.os, "replace", replace)
    with pytest.raises(OSError), atomic.staged_folder(out, replace=("a", "b")) as stage:
        (stage / "a").write_text("new a")
        (stage / "b").write_text("new b")
    assert _tree(out) == [("a", "old a"), ("b", "old b")] and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_check_writable_and_a_file_in_the_way(tmp_path):
    atomic.check_writable(tmp_path / "new" / "x.pt")
    assert list((tmp_path / "new").iterdir()) == []
    (tmp_path / "file").write_text("")
    with pytest.raises(NotADirectoryError, match="not a folder"), atomic.staged_folder(tmp_path / "file"):
        pass
