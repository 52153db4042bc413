"""The semantic map of a process and its keyframes, shared by the mapping, rendering and
discovery nodes of that process (``discovery_node`` runs all three in one process, so the map is
never shipped between processes), with one lock around every access.

Saving writes the map and, beside it, ``<path>.keyframes.json`` (the poses the finalize step
renders again).  No rclpy here: the nodes that share a store import it.
"""

from __future__ import annotations

import json
import os
import threading
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from scim_ros.data.atomic import atomic_write_text

__all__ = ["Keyframe", "MapStore"]


@dataclass
class Keyframe:
    """A frame that went into the map: what the finalize step needs to render it again."""

    stamp_ns: int
    frame_id: str
    pose: np.ndarray  # 4x4 camera-to-world
    K: np.ndarray     # 3x3
    width: int
    height: int

    def to_json(self) -> dict:
        d = asdict(self)
        d["pose"] = self.pose.tolist()
        d["K"] = self.K.tolist()
        return d

    @classmethod
    def from_json(cls, d: dict) -> Keyframe:
        return cls(int(d["stamp_ns"]), str(d["frame_id"]), np.asarray(d["pose"], np.float64),
                   np.asarray(d["K"], np.float64), int(d["width"]), int(d["height"]))


class MapStore:
    """The semantic map of a process and its keyframes, shared by the mapping, rendering and
    discovery nodes; every access holds :attr:`lock` (integration, rendering and the voxel
    publisher run in different threads)."""

    def __init__(self, semantic_map: Any = None) -> None:
        self.map = semantic_map
        self.keyframes: list[Keyframe] = []
        self.lock = threading.RLock()
        self.version = 0  # bumped on every change (voxel publisher publishes only changed maps)

    def add_keyframe(self, kf: Keyframe) -> None:
        with self.lock:
            self.keyframes.append(kf)
            self.version += 1

    def snapshot_keyframes(self) -> list[Keyframe]:
        with self.lock:
            return list(self.keyframes)

    def save(self, path: str | os.PathLike) -> Path:
        """Map to ``path`` and keyframes to ``<path>.keyframes.json`` (each atomically)."""
        path = Path(path)
        with self.lock:
            if self.map is None:
                raise RuntimeError("there is no map to save")
            self.map.save(path)
            doc = {"keyframes": [k.to_json() for k in self.keyframes]}
        kf_path = Path(str(path) + ".keyframes.json")
        atomic_write_text(kf_path, json.dumps(doc))
        return path

    def load(self, path: str | os.PathLike, device: str = "CPU:0") -> int:
        """Replace map and keyframes by the saved ones; returns the number of keyframes."""
        from scim_ros.mapping.semantic_map import SemanticMap  # open3d + torch: only when a map is loaded

        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"map file {path} does not exist")
        new_map = SemanticMap.load(path, device=device)
        kf_path = Path(str(path) + ".keyframes.json")
        kfs = []
        if kf_path.is_file():
            kfs = [Keyframe.from_json(d) for d in json.loads(kf_path.read_text())["keyframes"]]
        with self.lock:
            self.map = new_map
            self.keyframes = kfs
            self.version += 1
        return len(kfs)
