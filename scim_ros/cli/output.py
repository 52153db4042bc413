"""What the verbs print when their output cannot be written (a read-only folder, a full disk): one line that
names the output and the operating system's reason, never a traceback."""

from __future__ import annotations

import os


def write_failure(out: str | os.PathLike, exc: OSError) -> str:
    """``"cannot write OUT: <reason> (<the file the system named>)"``."""
    reason = exc.strerror or str(exc) or type(exc).__name__
    where = exc.filename if exc.filename is not None else None
    detail = f" ({where})" if where is not None and os.fspath(where) != os.fspath(out) else ""
    return f"cannot write {out}: {reason}{detail}"
