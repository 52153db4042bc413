"""Atomic file writes: a temp file in the target's folder, then ``os.replace``.

Why: a run killed mid-write must never leave a file that looks complete. Every file output of the package
(text, arrays, images, checkpoints, maps) goes through here; a writer that needs a path rather than a file
object (``np.savez``, PIL, ``torch.save``, Open3D) uses :func:`atomic_path`. Outputs are made ``0o644``
(``mkstemp`` creates ``0o600``). A step with several outputs writes them into :func:`staged_folder` and they
appear together; :func:`check_writable` lets a long step fail before it starts when its output cannot be written.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

FILE_MODE = 0o644
DIR_MODE = 0o755


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp") -> Iterator[Path]:
    """A temp path next to ``path`` for the block to write; renamed onto ``path`` when the block succeeds and
    removed when it fails (``suffix`` keeps the extension some writers infer the format from)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def atomic_write(path: str | os.PathLike, write: Callable[[IO[Any]], None], mode: str = "w",
                 suffix: str = ".tmp", **open_kwargs: Any) -> Path:
    """Call ``write(fh)`` on a temp file next to ``path`` (opened with ``mode``) and rename it onto ``path``."""
    with atomic_path(path, suffix) as tmp, open(tmp, mode, **open_kwargs) as fh:
        write(fh)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write(path, lambda fh: fh.write(text))


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    return atomic_write(path, lambda fh: fh.write(data), mode="wb")


def atomic_save_png(path: str | os.PathLike, array: Any) -> Path:
    """An image array (uint8 RGB, uint16 labels, ...) as PNG."""
    import numpy as np
    from PIL import Image

    with atomic_path(path, ".png") as tmp:
        Image.fromarray(np.ascontiguousarray(array)).save(tmp, format="PNG")
    return Path(path)


def atomic_save_figure(fig: Any, path: str | os.PathLike, dpi: int = 100) -> Path:
    """Save a matplotlib figure atomically (format from the extension, PNG by default) and close it."""
    import matplotlib.pyplot as plt

    ext = Path(path).suffix or ".png"
    try:
        with atomic_path(path, ext) as tmp:
            fig.savefig(tmp, dpi=dpi, format=ext.lstrip("."))
    finally:
        plt.close(fig)
    return Path(path)


def check_writable(path: str | os.PathLike) -> None:
    """Raise ``OSError`` (naming the folder) unless a file can be created next to ``path`` (its folder is made)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, probe = tempfile.mkstemp(prefix=f".{path.name}.probe-", dir=path.parent)
    os.close(fd)
    os.unlink(probe)


@contextmanager
def staged_folder(out: str | os.PathLike, replace: tuple[str, ...] = ()) -> Iterator[Path]:
    """A temporary folder next to ``out`` for the block to write a set of outputs into.

    When the block succeeds, its entries move into ``out`` (which is the renamed temporary folder when it did not
    exist) and replace the entries of ``out`` named in ``replace`` as a whole: an old entry the block did not
    write again is removed too, and other entries of ``out`` are kept. When the block fails, ``out`` is left as it
    was. The temporary folder is created before the block runs, so an unwritable ``out`` fails at once.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"output {out} exists and is not a folder")
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        base = out.parent
        stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.tmp-", dir=base))
    except PermissionError:
        if not out.is_dir():
            raise
        base = out  # only the output folder itself is writable: stage inside it
        stage = Path(tempfile.mkdtemp(prefix=".staged.tmp-", dir=base))
    try:
        yield stage
        if not out.exists():
            os.chmod(stage, DIR_MODE)
            os.rename(stage, out)
            return
        _swap_entries(stage, out, base, tuple(replace))
    finally:
        if stage.exists():
            shutil.rmtree(stage, ignore_errors=True)


def _swap_entries(stage: Path, out: Path, base: Path, replace: tuple[str, ...]) -> None:
    """Move ``replace`` (and every entry of ``stage``) of ``out`` aside, the entries of ``stage`` in, drop the old
    ones; on a failure the old entries are put back."""
    names = sorted(set(replace) | {p.name for p in stage.iterdir()})
    old = Path(tempfile.mkdtemp(prefix=".replaced.tmp-" if base == out else f".{out.name}.old-", dir=base))
    moved: list[str] = []
    installed: list[str] = []
    try:
        for name in names:
            if (out / name).exists() or (out / name).is_symlink():
                os.replace(out / name, old / name)
                moved.append(name)
        for entry in sorted(stage.iterdir()):
            os.replace(entry, out / entry.name)
            installed.append(entry.name)
    except BaseException:
        for name in installed:
            _remove(out / name)
        for name in moved:
            os.replace(old / name, out / name)
        raise
    finally:
        shutil.rmtree(old, ignore_errors=True)


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink()
