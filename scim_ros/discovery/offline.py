"""Discovery on a recorded bag, offline: the ROS graph's finalize step without ROS.

Same core as the graph: read colour / depth / pose / camera info from the bag, segment every frame,
integrate the semantic map, render it into every pose, run discovery (samples, descriptors, GP search
over HDBSCAN, dense nearest-sample assignment, pseudo-label compilation) and write its outputs
(``pipeline.write_outputs``), which appear in the output folder together or not at all. Used by ``scim discover``.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

from scim_ros.data.atomic import staged_folder
from scim_ros.data.bag import BagError, bag_info
from scim_ros.discovery import descriptors as ds
from scim_ros.discovery import pipeline as dc
from scim_ros.errors import DiscoveryError
from scim_ros.mapping.config import MapConfig
from scim_ros.mapping.semantic_map import SemanticMap
from scim_ros.perception import segmentation as seg

FEATURE_BUDGET = 1 << 30   # keep every frame's features below this many bytes ("auto")


# what a run writes into its output folder: replaced as a whole by the next run (with force)
OUTPUTS = ("pseudolabels", "pseudolabels_bag", "classes.json", "trace.csv", "trace.png", "discovery.json")


def discover_bag(bag: str | os.PathLike, out: str | os.PathLike, config: dc.DiscoveryConfig, *,
                 model: str | os.PathLike | None, delta: float | None, map_config: MapConfig, keep_features: str,
                 batch_size: int, device: str, storage: str,
                 max_frames: int | None = None, threads: int | None = None, write_bag: bool = True,
                 force: bool = False, log: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Discovery over the frames of ``bag``; writes into ``out`` and returns a JSON-able summary.

    ``config.delta`` is replaced by ``delta``, else by the checkpoint's calibrated delta (an error when
    it has none). ``keep_features``: ``all`` keeps the segmentation features of every frame (fast),
    ``sampled`` only of the sampled frames and recomputes the others for the dense assignment
    (memory), ``auto`` all below :data:`FEATURE_BUDGET`. ``max_frames``: the first N frames (None: all).

    The outputs (:data:`OUTPUTS`) are written into a temporary folder next to ``out`` and moved into
    place when all of them are complete; a failed run leaves ``out`` as it was. Outputs of an earlier run
    in ``out`` are an error unless ``force``, and are then replaced as a whole (an old bag beside new
    PNGs never stays). Frames left out are counted by reason (``summary["skipped"]``, see
    ``pipeline.FRAME_DROPS``), frames without valid depth among them. Raises :class:`BagError`,
    ``ValueError`` or ``FileNotFoundError`` on bad input, ``OSError`` when ``out`` cannot be written.
    """
    log = log or (lambda text: None)
    out = Path(out)
    t_start = time.perf_counter()
    if max_frames is not None and int(max_frames) < 1:
        raise DiscoveryError(f"max_frames must be >= 1 (None: all frames), got {max_frames}")
    info = bag_info(bag)
    missing = [t for t in dc.BAG_TOPICS.values() if t not in info.topics]
    if missing:
        raise BagError(f"bag {bag} lacks topic(s) {missing} (has {sorted(info.topics)})")
    earlier = [name for name in OUTPUTS if (out / name).exists()]
    if earlier and not force:
        raise DiscoveryError(f"{out} holds outputs of an earlier run ({', '.join(earlier)}); pass --force to "
                             "replace them")
    ds.check_names(config.descriptors)

    seg.set_threads(threads)
    segmenter = seg.load_checkpoint(model, device=device)
    delta = delta if delta is not None else segmenter.delta
    if delta is None:
        raise ValueError(f"checkpoint {model or seg.default_checkpoint_path()} has no calibrated delta "
                         "(meta['uncertainty']['delta']); pass --delta")
    config = replace(config, delta=float(delta))
    config.validate()
    with staged_folder(out, replace=OUTPUTS) as stage:
        summary = _discover(bag, stage, info, config, segmenter, map_config, keep_features, batch_size, storage,
                            max_frames, threads, write_bag, log, t_start)
    for key in ("pseudolabels_dir", "bag"):
        if key in summary:
            summary[key] = str(out / Path(summary[key]).name)
    return summary


def _discover(bag: str | os.PathLike, stage: Path, info: Any, config: dc.DiscoveryConfig, segmenter: Any,
              map_config: MapConfig, keep_features: str, batch_size: int, storage: str, max_frames: int | None,
              threads: int | None, write_bag: bool, log: Callable[[str], None], t_start: float) -> dict[str, Any]:
    """The work of :func:`discover_bag`, its outputs written into ``stage``."""
    n_color = info.topics[dc.BAG_TOPICS["color"]][1]
    n_frames = min(n_color, max_frames) if max_frames else n_color
    feature_step = 1
    if keep_features == "sampled" or (keep_features == "auto" and n_frames > 0):
        # features are 1/8 of the image, F channels float32
        probe: dict[str, int] = {}
        first = next(iter(dc.bag_frames(bag, max_frames=1, stats=probe)), None)
        if first is None:
            raise BagError(f"bag {bag} has no complete frame (colour + depth + pose + camera info); dropped: "
                           f"{dc.describe_drops(probe)}")
        h, w = -(-first.color.shape[0] // 8), -(-first.color.shape[1] // 8)
        need = n_frames * 256 * h * w * 4
        if keep_features == "sampled" or need > FEATURE_BUDGET:
            feature_step = config.frame_step
    kwargs = {**map_config.map_kwargs(), "num_classes": max(segmenter.class_ids), "o3d_threads": threads,
              "torch_threads": threads}
    smap = SemanticMap(**kwargs)
    last: dict[str, Any] = {"stage": None, "t": 0.0}

    def progress(ev: dict) -> None:
        now = time.perf_counter()
        done, total = ev.get("done", 0), ev.get("total", 0)
        if ev["stage"] != last["stage"] or now - last["t"] > 5 or (total and done == total):
            extra = f" best={ev['best']:.3f}" if "best" in ev else ""
            log(f"[{now - t_start:7.1f}s] {ev['stage']}: {done}/{total or '?'}{extra}")
            last.update(stage=ev["stage"], t=now)

    stats: dict[str, int] = {}
    frames = dc.bag_frames(bag, max_frames=max_frames, stats=stats)
    try:
        records = dc.build_records(frames, segmenter, smap, feature_step=feature_step, batch_size=batch_size,
                                   progress=progress, skipped=stats)
    except DiscoveryError as exc:
        if any(stats.values()) and "dropped" not in str(exc):
            raise DiscoveryError(f"bag {bag}: {exc} (dropped: {dc.describe_drops(stats)})") from exc
        raise DiscoveryError(f"bag {bag}: {exc}") from exc
    skipped = {k: int(v) for k, v in stats.items() if v}
    if skipped:
        log(f"skipped frames: {dc.describe_drops(skipped)}")
    log(f"map: {len(records)} frames, {smap.stats().get('blocks_used', '?')} blocks")
    surface = smap.surface()
    features_fn = dc.segmenter_features_fn(segmenter) if feature_step > 1 else None
    result = dc.run_discovery(records, surface, config, progress=progress, out_dir=stage, features_fn=features_fn)
    rep = dc.write_outputs(result, records, stage, storage=storage, write_bag=write_bag)
    novel = {k: v for k, v in result.classes.items() if v["kind"] == "novel"}
    return {"frames": len(records), "skipped": skipped, "samples": len(result.samples), "novel": len(novel),
            "classes": {str(k): v["name"] for k, v in sorted(result.classes.items())},
            "objective": result.params.get("objective"), "weights": result.weights,
            "seconds": round(time.perf_counter() - t_start, 1), **rep}
