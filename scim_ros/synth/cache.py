"""The on-disk cache of generated scenes: :func:`cached_scene` generates a scene once under
``<cache>/synth/<key>`` and hands the same folders to every later or parallel caller.

The cache root (:func:`cache_root`) is ``$SCIM_CACHE``, else the user's cache directory
(``$XDG_CACHE_HOME/scim_ros`` or ``~/.cache/scim_ros``), so it works from any install of the package;
other components (base models of other recipes) keep their files under the same root.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

from scim_ros.synth.generator import GENERATOR_VERSION, generate_scene, parse_novel


def cache_root() -> Path:
    """Root of the project cache: ``$SCIM_CACHE`` if set, else ``$XDG_CACHE_HOME/scim_ros`` or
    ``~/.cache/scim_ros``."""
    env = os.environ.get("SCIM_CACHE")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "scim_ros"


def cache_key(seed: int, novel: Sequence[str | int], n_frames: int, width: int, height: int,
              trajectories: int) -> str:
    """Name of a scene's cache folder: generator version, seed, novel ids, frames, size and trajectories."""
    ids = parse_novel(novel)
    nv = "-".join(str(i) for i in ids) or "none"
    return f"v{GENERATOR_VERSION}_s{int(seed)}_n{nv}_f{n_frames}_{width}x{height}_t{trajectories}"


def cached_scene(seed: int, novel: Sequence[str | int] = ("television",), n_frames: int = 300, width: int = 320,
                 height: int = 240, trajectories: int = 2, cache_dir: str | os.PathLike | None = None,
                 threads: int | None = None) -> list[Path]:
    """Trajectory folders of a synthetic scene, generated once into ``<cache>/synth/<key>``.

    ``cache_dir`` replaces ``<cache>/synth`` (``<cache>`` is :func:`cache_root`).
    Safe for parallel callers: one generates under a lock into a temporary folder that is renamed
    when complete; the others wait on the lock and reuse it. A killed run leaves only a ``.tmp`` folder.
    """
    base = Path(cache_dir) if cache_dir is not None else cache_root() / "synth"
    key = cache_key(seed, novel, n_frames, width, height, trajectories)
    dest = base / key
    paths = [dest / f"synth_{int(seed)}_{t:02d}" for t in range(trajectories)]
    if (dest / "COMPLETE").is_file():
        return paths
    base.mkdir(parents=True, exist_ok=True)
    with open(base / f".{key}.lock", "a+") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            if (dest / "COMPLETE").is_file():
                return paths
            if dest.exists():  # left by an interrupted, older layout: not complete, rebuild
                shutil.rmtree(dest)
            tmp = Path(tempfile.mkdtemp(prefix=f".{key}.", suffix=".tmp", dir=base))
            try:
                generate_scene(tmp, seed, novel=novel, n_frames=n_frames, width=width, height=height,
                               trajectories=trajectories, threads=threads)
                (tmp / "COMPLETE").write_text(json.dumps({"key": key, "files": sum(1 for _ in tmp.rglob("*"))}))
                os.rename(tmp, dest)
            except BaseException:
                shutil.rmtree(tmp, ignore_errors=True)
                raise
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    return paths

