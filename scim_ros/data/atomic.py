"""Atomic file writes: a temp file in the target's folder, then ``os.replace``.

Why: a run killed mid-write must never leave a file that looks complete. Every file output of the package
(text, arrays, images, checkpoints, maps) goes through here; a writer that needs a path rather than a file
object (``np.savez``, PIL, ``torch.save``, Open3D) uses :func:`atomic_path`. Outputs are made ``0o644``
(``mkstemp`` creates ``0o600``).
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

FILE_MODE = 0o644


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
