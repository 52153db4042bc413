"""Stamp synchroniser: groups the messages of several topics that share one header stamp
(it stands in for ``message_filters``, which is not on PyPI).

Timeouts are measured on the *monotonic wall clock* of the receiving process, not on ROS time: with
``use_sim_time`` the ``/clock`` of the player may pause (lossless mode waits for the graph) and a
sim-time timeout would then never fire."""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from scim_ros.ros.runtime import Counters


@dataclass
class SyncGroup:
    """A complete set of items that share one header stamp."""

    stamp_ns: int
    items: dict[str, Any]

    def __getitem__(self, name: str) -> Any:
        return self.items[name]


@dataclass
class _Pending:
    items: dict[str, Any] = field(default_factory=dict)
    since: float = 0.0


class StampSynchronizer:
    """Groups items of several streams by exact header stamp, with a bounded wait.

    ``topics`` must all deliver an item with the same stamp; ``lookups`` are filled at completion
    time by a function ``stamp_ns -> item | None`` (e.g. a pose buffer with tolerance, or the latest
    camera info), re-tried on every :meth:`poll`. A group is emitted (callback and return value) when
    complete. Items are dropped -- and counted per reason in :attr:`counters` as ``drop_<reason>`` --
    when a group waits longer than ``timeout_s`` (``timeout``, also per missing stream as
    ``missing_<name>``), when more than ``max_pending`` stamps are pending (``overflow``: oldest
    first), when a stream already delivered a newer stamp (``superseded``, with ``assume_ordered``:
    reliable FIFO streams never deliver older stamps later, so the missing item was dropped
    upstream), for a repeated item (``duplicate``) or for an item of a stamp already emitted or
    dropped (``late``). The callback is called under the synchroniser's lock, so groups reach it in
    completion order (stamp order for FIFO streams) whichever thread adds; it must not block.
    """

    def __init__(self, topics: Iterable[str], lookups: dict[str, Callable[[int], Any]] | None = None,
                 timeout_s: float = 10.0, max_pending: int = 60, assume_ordered: bool = True,
                 callback: Callable[[SyncGroup], None] | None = None, counters: Counters | None = None,
                 clock: Callable[[], float] = time.monotonic):
        self.topics = list(topics)
        if not self.topics:
            raise ValueError("a synchroniser needs at least one topic")
        if len(set(self.topics)) != len(self.topics):
            raise ValueError(f"synchroniser topics repeat: {self.topics}")
        self.lookups = dict(lookups or {})
        if float(timeout_s) <= 0:
            raise ValueError(f"sync timeout must be > 0 s, not {timeout_s!r}")
        if int(max_pending) < 1:
            raise ValueError(f"sync max_pending must be >= 1, not {max_pending!r}")
        self.timeout_s = float(timeout_s)
        self.max_pending = int(max_pending)
        self.assume_ordered = bool(assume_ordered)
        self.callback = callback
        self.counters = counters if counters is not None else Counters()
        self.clock = clock
        self._pending: dict[int, _Pending] = {}
        self._newest: dict[str, int] = {}
        self._done: collections.OrderedDict[int, None] = collections.OrderedDict()
        self._lock = threading.RLock()

    # -- bookkeeping
    def _drop(self, stamp: int, reason: str) -> None:
        p = self._pending.pop(stamp, None)
        self.counters.inc(f"drop_{reason}")
        if p is not None:
            for name in self.topics:
                if name not in p.items:
                    self.counters.inc(f"missing_{name}")
            for name, fn in self.lookups.items():
                if fn(stamp) is None:
                    self.counters.inc(f"missing_{name}")
        self._mark_done(stamp)

    def _mark_done(self, stamp: int) -> None:
        self._done[stamp] = None
        while len(self._done) > 4 * self.max_pending + 100:
            self._done.popitem(last=False)

    def _try_complete(self, stamp: int) -> SyncGroup | None:
        p = self._pending.get(stamp)
        if p is None or any(t not in p.items for t in self.topics):
            return None
        extra = {}
        for name, fn in self.lookups.items():
            v = fn(stamp)
            if v is None:
                return None
            extra[name] = v
        del self._pending[stamp]
        self._mark_done(stamp)
        self.counters.inc("synced")
        return SyncGroup(stamp, {**p.items, **extra})

    def _emit(self, groups: list[SyncGroup]) -> list[SyncGroup]:
        if self.callback is not None:
            for g in groups:
                self.callback(g)
        return groups

    # -- API
    def add(self, topic: str, stamp_ns: int, item: Any) -> list[SyncGroup]:
        """Add one item; returns (and calls back with) the groups this completed, oldest first."""
        if topic not in self.topics:
            raise KeyError(f"unknown synchroniser topic {topic!r} (known: {self.topics})")
        s = int(stamp_ns)
        out: list[SyncGroup] = []
        with self._lock:
            if s in self._done:
                self.counters.inc("drop_late")
                return []
            p = self._pending.get(s)
            if p is None:
                p = self._pending[s] = _Pending(since=self.clock())
            if topic in p.items:
                self.counters.inc("drop_duplicate")
            else:
                p.items[topic] = item
            if self.assume_ordered:
                newest = self._newest.get(topic)
                if newest is None or s > newest:
                    self._newest[topic] = s
                    for old in [t for t in self._pending if t < s and topic not in self._pending[t].items]:
                        self._drop(old, "superseded")
            # every completable group in stamp order (an older one may have become complete through a
            # lookup stored by another thread since its last poll)
            out += self._expire()
            while len(self._pending) > self.max_pending:
                self._drop(min(self._pending), "overflow")
            # the callback runs under the lock: two threads completing consecutive stamps would
            # otherwise hand them on in either order (a burst integrated 3.2 s before 3.17 s once)
            return self._emit(out)

    def poll(self) -> list[SyncGroup]:
        """Re-try lookups of complete-but-waiting groups and expire old ones (call from a timer or
        whenever a looked-up source changes)."""
        with self._lock:
            return self._emit(self._expire())

    def _expire(self) -> list[SyncGroup]:
        out: list[SyncGroup] = []
        now = self.clock()
        for s in sorted(self._pending):
            g = self._try_complete(s)
            if g is not None:
                out.append(g)
            elif now - self._pending[s].since > self.timeout_s:
                self._drop(s, "timeout")
        return out

    def flush(self) -> int:
        """Drop everything pending (counted as ``timeout``); returns how many stamps were dropped."""
        with self._lock:
            stamps = list(self._pending)
            for s in stamps:
                self._drop(s, "timeout")
            return len(stamps)

    @property
    def pending(self) -> int:
        with self._lock:
            return len(self._pending)

    def drops(self) -> dict[str, int]:
        """Dropped stamps per reason."""
        return {k[5:]: v for k, v in self.counters.snapshot().items() if k.startswith("drop_")}


