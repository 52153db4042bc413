"""What the mapper keeps of the stream for discovery: colour, labels and features per stamp, bounded.

Discovery at the end of a trajectory needs, per frame, its colour, its single-frame labels and its
network features (the map renders the rest from the pose). A long trajectory does not fit in memory
as whole frames (640x480 with features is about 3.3 MiB a frame), and dropping the oldest frames would
lose the start of the room. So the buffer *thins* the stream evenly: it keeps every ``stride``-th
frame in arrival order (1 at first), and whenever the kept frames exceed ``max_frames`` or
``max_bytes`` it doubles ``stride`` and lets every other kept frame go. The frames that are left
cover the whole trajectory at an even spacing; discovery samples every ``frame_step``-th of them and
publishes pseudo-labels for each one. Every frame that goes, or is never kept, is counted.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["KeptFrame", "FrameBuffer"]


@dataclass
class KeptFrame:
    """One stamp's parts, each ``None`` until its message came."""

    color: np.ndarray | None = None
    frame_id: str = ""
    labels: np.ndarray | None = None
    features: np.ndarray | None = None

    @property
    def nbytes(self) -> int:
        return sum(int(a.nbytes) for a in (self.color, self.labels, self.features) if a is not None)


class FrameBuffer:
    """Per-stamp parts of the stream, thinned evenly to at most ``max_frames`` frames and ``max_bytes``.

    ``on_drop(reason)`` is called once per frame that goes (``"frame_buffer_thinned"``) or whose parts
    are not kept (``"frame_buffer_skipped"``), so the node can count them. ``seen`` stamps are
    remembered (the newest ``remember`` of them) so that a later part of a skipped frame is not kept
    either. Thread-safe.
    """

    def __init__(self, max_frames: int, max_bytes: int | None = None,
                 on_drop: Callable[[str], None] | None = None, remember: int = 100_000) -> None:
        if max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {max_frames}")
        if max_bytes is not None and max_bytes < 1:
            raise ValueError(f"max_bytes must be >= 1 (or None), got {max_bytes}")
        self.max_frames = int(max_frames)
        self.max_bytes = None if max_bytes is None else int(max_bytes)
        self.on_drop = on_drop or (lambda reason: None)
        self.remember = int(remember)
        self.stride = 1
        self.nbytes = 0
        self._frames: dict[int, KeptFrame] = {}
        self._index: collections.OrderedDict[int, int] = collections.OrderedDict()   # stamp -> arrival index
        self._next = 0
        self._lock = threading.Lock()

    def put(self, stamp_ns: int, **parts: object) -> bool:
        """Store ``parts`` (``color``, ``frame_id``, ``labels``, ``features``) of a stamp; False when the
        stamp is not kept (thinned away)."""
        with self._lock:
            idx = self._index.get(stamp_ns)
            if idx is None:
                idx = self._index[stamp_ns] = self._next
                self._next += 1
                while len(self._index) > self.remember:
                    self._index.popitem(last=False)
                if idx % self.stride:
                    self.on_drop("frame_buffer_skipped")
                    return False
            f = self._frames.get(stamp_ns)
            if f is None:
                if idx % self.stride:   # a later part of a frame that is not kept
                    return False
                f = self._frames[stamp_ns] = KeptFrame()
            self.nbytes -= f.nbytes
            for k, val in parts.items():
                setattr(f, k, val)
            self.nbytes += f.nbytes
            while len(self._frames) > self.max_frames or (self.max_bytes is not None and self.nbytes > self.max_bytes):
                if not self._thin():
                    break
            return stamp_ns in self._frames

    def _thin(self) -> bool:
        """Double the stride and let the kept frames off it go; False when nothing could go."""
        if len(self._frames) <= 1:
            # one frame over the byte budget on its own: it goes too, nothing is kept beyond the budget
            if self._frames and self.max_bytes is not None and self.nbytes > self.max_bytes:
                self._frames.clear()
                self.nbytes = 0
                self.on_drop("frame_buffer_thinned")
            return False
        self.stride *= 2
        for stamp in [s for s in self._frames if self._index.get(s, 1) % self.stride]:
            self.nbytes -= self._frames.pop(stamp).nbytes
            self.on_drop("frame_buffer_thinned")
        return True

    def get(self, stamp_ns: int) -> KeptFrame | None:
        with self._lock:
            return self._frames.get(stamp_ns)

    def expects(self, stamp_ns: int) -> bool:
        """Whether parts of ``stamp_ns`` would be kept (unseen stamps: True; thinned-away ones: False)."""
        with self._lock:
            idx = self._index.get(stamp_ns)
            return idx is None or idx % self.stride == 0

    def stamps(self) -> list[int]:
        """Kept stamps in arrival order."""
        with self._lock:
            return sorted(self._frames, key=lambda s: self._index.get(s, -1))

    def __len__(self) -> int:
        with self._lock:
            return len(self._frames)
