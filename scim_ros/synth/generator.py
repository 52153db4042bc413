"""Generating a synthetic scene: :func:`generate_scene` builds the room of a seed, renders each of its camera
trajectories and writes them as ScanNet export folders ``synth_<seed>_<kk>`` with a ``scene_meta.json``.

Trajectory ``_00`` is the training orbit and ``_01`` a new path in the same room. Every random draw comes
from ``numpy`` generators seeded by the seed, the trajectory and the frame, so the same arguments give
byte-identical files whatever the thread, batch, pipeline or worker settings.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from scim_ros.data.classes import NOVEL_CLASS_IDS, class_name, nyu40_id
from scim_ros.data.scene import Frame, begin_export, finish_export, write_frame_files
from scim_ros.errors import SynthError
from scim_ros.synth.furniture import build_room
from scim_ros.synth.render import Renderer
from scim_ros.synth.room import Room
from scim_ros.synth.trajectory import make_trajectory

GENERATOR_VERSION = 4  # written into every scene and the cache key: raise it when the output changes
NUM_LABELS = 41  # label ids 0 (unlabelled) .. 40 (NYU40)
# what one call may ask for (the render buffers grow with width x height: 4096 x 4096 is 16.8 M rays a frame)
MIN_SIDE, MAX_SIDE = 8, 4096
MAX_FRAMES = 100_000          # per trajectory
MAX_TRAJECTORIES = 100


def parse_novel(novel: Sequence[str | int] | str | int | None) -> list[int]:
    """Novel class names or ids -> sorted unique ids among television 25, books 23, towel 27."""
    if novel is None:
        return []
    if isinstance(novel, (str, int)):
        novel = [novel]
    out = set()
    for n in novel:
        i = int(n) if isinstance(n, int) or str(n).isdigit() else nyu40_id(str(n))
        if i not in NOVEL_CLASS_IDS:
            raise SynthError(f"novel class {n!r} is not one of "
                             + ", ".join(f"{class_name(k)} ({k})" for k in NOVEL_CLASS_IDS))
        out.add(i)
    return sorted(out)


def check_scene_size(n_frames: int, width: int, height: int, trajectories: int = 1) -> None:
    """:class:`SynthError` unless frames, size and trajectories are within :data:`MAX_FRAMES`,
    ``MIN_SIDE``..:data:`MAX_SIDE` and :data:`MAX_TRAJECTORIES`."""
    for what, value, lo, hi in (("width", width, MIN_SIDE, MAX_SIDE), ("height", height, MIN_SIDE, MAX_SIDE),
                                ("frames per trajectory", n_frames, 1, MAX_FRAMES),
                                ("trajectories", trajectories, 1, MAX_TRAJECTORIES)):
        if not lo <= int(value) <= hi:
            raise SynthError(f"{what} must be in {lo}..{hi}, got {value}")


def _threads(threads: int | None) -> int:
    if threads is not None:
        return int(threads)
    try:
        return int(os.environ.get("OMP_NUM_THREADS", "0"))
    except ValueError:
        return 0


def generate_scene(out_root: str | os.PathLike, seed: int, novel: Sequence[str | int] = ("television",),
                   n_frames: int = 300, width: int = 320, height: int = 240, trajectories: int = 2,
                   threads: int | None = None, batch: int = 8, jpeg_quality: int = 92,
                   overwrite: bool = False, pipeline: bool = True, workers: int | None = None) -> list[Path]:
    """Generate room ``seed`` and its trajectories as ScanNet export folders ``synth_<seed>_<kk>``.

    Returns the trajectory folders. Each is built under a temporary name and renamed when complete.
    ``threads``: Open3D ray-casting threads (default ``OMP_NUM_THREADS``, 0 = all). ``pipeline``
    encodes/writes frames in a background thread while the next batch renders. ``workers``: processes
    rendering trajectories in parallel (default: up to 2 for scenes big enough to repay the start-up).
    Output does not depend on ``threads``, ``batch``, ``pipeline`` or ``workers``.
    """
    out_root = Path(out_root)
    ids = parse_novel(novel)
    check_scene_size(n_frames, width, height, trajectories)
    if batch < 1:
        raise SynthError(f"batch must be >= 1, got {batch}")
    room = build_room(seed, ids)
    missing = sorted(set(ids) - set(room.novel))
    if missing:
        raise RuntimeError(f"synth seed {seed}: could not place novel classes {missing} in the room")
    folders = [out_root / f"synth_{seed}_{traj:02d}" for traj in range(trajectories)]
    for folder in folders:
        if folder.exists() and not overwrite:
            raise FileExistsError(f"{folder} exists (pass overwrite=True / --overwrite to replace it)")
    nthreads = _threads(threads)
    if workers is None:
        big = n_frames * width * height >= 60 * 320 * 240
        workers = min(trajectories, 2, os.cpu_count() or 1) if big else 1
    jobs = [(folder, int(seed), ids, traj, n_frames, width, height, nthreads, batch, jpeg_quality, pipeline)
            for traj, folder in enumerate(folders)]
    if workers <= 1:
        for job in jobs:
            _render_trajectory(*job, room=room)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        per = max(1, (nthreads or (os.cpu_count() or 1)) // workers)
        jobs = [(*job[:7], per, *job[8:]) for job in jobs]
        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as ex:
            for f in [ex.submit(_render_trajectory, *job) for job in jobs]:
                f.result()
    return folders


def _render_trajectory(folder: Path, seed: int, ids: list[int], traj: int, n_frames: int, width: int, height: int,
                       threads: int, batch: int, jpeg_quality: int, pipeline: bool, room: Room | None = None) -> Path:
    """Render one trajectory of room ``seed`` into ``folder`` (a worker-process entry point too)."""
    room = build_room(seed, ids) if room is None else room
    renderer = Renderer(room, width, height, threads=threads)
    kind = "orbit" if traj % 2 == 0 else "wander"
    rng = np.random.default_rng([int(seed), 1, traj])
    poses = make_trajectory(room, rng, n_frames, kind)
    e_ph, e_f = rng.uniform(0, 2 * np.pi, 2), rng.uniform(0.5, 2.0, 2)
    tt = np.arange(n_frames) / max(n_frames, 1)
    exposure = 1.0 + 0.07 * np.sin(e_ph[0] + 2 * np.pi * e_f[0] * tt) + 0.04 * np.sin(e_ph[1] + 6 * np.pi * e_f[1] * tt)
    if folder.exists():
        shutil.rmtree(folder)
    tmp = begin_export(folder)
    stats = {c: [0, 0.0] for c in ids}
    hist = np.zeros(NUM_LABELS, np.int64)
    try:
        with ThreadPoolExecutor(1) as pool:
            pending = []
            for b0 in range(0, n_frames, batch):
                idx = list(range(b0, min(n_frames, b0 + batch)))
                rngs = [np.random.default_rng([int(seed), 2, traj, i]) for i in idx]
                outs = renderer.render(poses[idx], rngs, exposure[idx])
                for i, o in zip(idx, outs):
                    fr = Frame(index=i, stamp_ns=int(round(i * 1e9 / 30.0)), color=o["color"], depth=o["depth"],
                               pose=poses[i], K=renderer.K, labels=o["labels"], instances=o["instances"])
                    counts = np.bincount(o["labels"].ravel(), minlength=NUM_LABELS)[:NUM_LABELS]
                    hist += counts
                    for c in ids:
                        share = counts[c] / o["labels"].size
                        stats[c][0] += int(share >= 0.02)
                        stats[c][1] += float(share)
                    if pipeline:
                        pending.append(pool.submit(write_frame_files, tmp, fr, jpeg_quality))
                    else:
                        write_frame_files(tmp, fr, jpeg_quality)
                while len(pending) > 2 * batch:  # bounded queue: memory stays flat
                    pending.pop(0).result()
            for f in pending:
                f.result()
        meta = {
            "generator": "scim_ros.synth.generator", "generator_version": GENERATOR_VERSION, "seed": int(seed),
            "trajectory": traj, "trajectory_kind": kind, "role": "train" if traj == 0 else "new",
            "n_frames": n_frames, "width": width, "height": height,
            "novel_requested": ids, "novel_present": room.novel,
            "novel_names": [class_name(c) for c in room.novel],
            "novel_visibility": {str(c): {"frames_ge_2pct": stats[c][0] / n_frames,
                                          "mean_pixel_share": stats[c][1] / n_frames} for c in ids},
            "classes_present": [int(c) for c in np.nonzero(hist)[0] if c > 0],
            "pixel_share": {str(c): float(hist[c] / hist.sum()) for c in np.nonzero(hist)[0]},
            "room_size": [float(x) for x in room.size],
            "objects": room.objects,
        }
        (tmp / "scene_meta.json").write_text(json.dumps(meta, indent=1, default=_json_default))
        finish_export(tmp, folder, renderer.K, renderer.K, identity_label_map=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return folder


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serialisable: {type(o)}")

