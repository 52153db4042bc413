"""What every node process shares: counters, a bounded queue, the ``/scim/status`` publisher,
callbacks that never take a node down and ``main()`` (signals, init, spin, orderly exit).

:class:`Counters` and :class:`BoundedQueue` import no ROS, so they are unit-tested without a graph. This module
imports nothing heavy at the top: the node package installs :data:`STOP`'s handlers from here before the node
modules import rclpy and torch (seconds), so a stop during that import is already handled."""

from __future__ import annotations

import collections
import json
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any

from scim_ros.allocator import keep_freed_memory
from scim_ros.ros.qos import status_qos

STATUS_TOPIC = "/scim/status"
# how long a node's close() waits for each of its threads after setting its stop: well inside the 5 s the
# launchers (scim launch, ros2 launch) give between SIGINT and SIGTERM
JOIN_TIMEOUT_S = 3.0


class Counters:
    """Thread-safe named counters (drops per reason, frames, errors) for ``/scim/status``."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._c: dict[str, int] = collections.defaultdict(int)

    def inc(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._c[name] += int(n)

    def get(self, name: str) -> int:
        with self._lock:
            return self._c.get(name, 0)

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(sorted(self._c.items()))


class BoundedQueue:
    """A FIFO of at most ``maxsize`` items for a worker thread; a full queue drops its *oldest*
    item (newest data wins for live input) and counts it, so a slow consumer never blocks the
    executor and memory stays bounded."""

    def __init__(self, maxsize: int, counters: Counters | None = None, drop_name: str = "dropped_queue_full"):
        if int(maxsize) < 1:
            raise ValueError(f"queue size must be >= 1, not {maxsize!r}")
        self.maxsize = int(maxsize)
        self._q: collections.deque[Any] = collections.deque()
        self._cv = threading.Condition()
        self._closed = False
        self.counters = counters if counters is not None else Counters()
        self.drop_name = drop_name

    def put(self, item: Any) -> Any | None:
        """Append ``item``; returns the dropped oldest item (or None)."""
        with self._cv:
            dropped = None
            if len(self._q) >= self.maxsize:
                dropped = self._q.popleft()
                self.counters.inc(self.drop_name)
            self._q.append(item)
            self._cv.notify()
            return dropped

    def get(self, timeout: float | None = None) -> Any | None:
        """Next item, or None on timeout / when closed and empty."""
        with self._cv:
            end = None if timeout is None else time.monotonic() + timeout
            while not self._q and not self._closed:
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0:
                    return None
                self._cv.wait(left)
            return self._q.popleft() if self._q else None

    def close(self) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify_all()

    def __len__(self) -> int:
        with self._cv:
            return len(self._q)




def is_shutdown_error(node: Any, exc: BaseException) -> bool:
    """Whether ``exc`` comes from the node being destroyed or its context shut down (the process is stopping),
    not from a bug: rclpy raises ``InvalidHandle`` / ``RCLError`` then."""
    if type(exc).__name__ == "InvalidHandle" and "destruction was requested" in str(exc):
        return True
    context = getattr(node, "context", None)
    return context is not None and not context.ok()


def publish(node: Any, publisher: Any, msg: Any) -> bool:
    """``publisher.publish(msg)``, or nothing (False) once ``node`` is being destroyed or its context is shut
    down: a worker thread that outlived the shutdown then ends quietly instead of with an RCLError traceback."""
    try:
        if not node.context.ok():
            return False
        publisher.publish(msg)
        return True
    except Exception as e:
        if is_shutdown_error(node, e):
            return False
        raise


def wait_acked(publishers: Iterable[Any], timeout_s: float, stop: threading.Event) -> bool:
    """Wait up to ``timeout_s`` until every reliable subscriber acknowledged every message of ``publishers``,
    in short slices, so that ``stop`` ends the wait at once; True when everything was acknowledged."""
    from rclpy.duration import Duration

    deadline = time.monotonic() + float(timeout_s)
    pending = list(publishers)
    while True:
        left = max(0.0, deadline - time.monotonic())  # 0: look once (a negative Duration would wait forever)
        pending = [p for p in pending if not p.wait_for_all_acked(Duration(nanoseconds=int(1e9 * min(0.1, left))))]
        if not pending:
            return True
        if left <= 0 or stop.is_set():
            return False


class AckPacer:
    """Paces a burst of reliable messages by their subscribers' acknowledgements: one :func:`wait_acked` after
    every ``every`` messages and one at the end (:meth:`flush`), not one per message. Each wait costs a
    round trip of the middleware (tens of ms), while a subscriber whose history holds more than ``every``
    messages loses none in between.  ``timeout_s`` <= 0: never waits."""

    def __init__(self, publishers: Iterable[Any], timeout_s: float, every: int) -> None:
        self.publishers = list(publishers)
        self.timeout_s = float(timeout_s)
        self.every = max(1, int(every))
        self.unacked = 0

    def sent(self, stop: threading.Event) -> None:
        """One more message (or set of messages, one per publisher) went out."""
        self.unacked += 1
        if self.unacked >= self.every:
            self.flush(stop)

    def flush(self, stop: threading.Event) -> bool:
        """Wait for everything sent so far; True when all of it was acknowledged (or nothing was waiting)."""
        waiting, self.unacked = self.unacked, 0
        return waiting == 0 or self.timeout_s <= 0 or wait_acked(self.publishers, self.timeout_s, stop)


class StatusPublisher:
    """Publishes ``/scim/status`` (std_msgs/String, JSON ``{"node", "stage", "progress", "counters",
    ...}``); transient-local (depth 10) so a late subscriber still sees the last stages. Once the node is
    shutting down a report is only kept in :attr:`last` (see :func:`publish`)."""

    def __init__(self, node: Any, topic: str = STATUS_TOPIC, counters: Counters | None = None):
        from std_msgs.msg import String

        self._String = String
        self.node = node
        self.name = node.get_name()  # (get_name fails once the node is destroyed)
        self.counters = counters
        self.pub = node.create_publisher(String, topic, status_qos())
        self.last: dict[str, Any] = {}

    def publish(self, stage: str, progress: float | None = None, counters: dict[str, int] | None = None,
                **extra: Any) -> dict[str, Any]:
        if counters is None and self.counters is not None:
            counters = self.counters.snapshot()
        doc: dict[str, Any] = {"node": self.name, "stage": stage,
                               "progress": None if progress is None else round(float(progress), 4),
                               "counters": dict(counters or {})}
        doc.update(extra)
        self.last = doc
        publish(self.node, self.pub, self._String(data=json.dumps(doc, default=_json_default)))
        return doc


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def wall_timer(node: Any, period_s: float, callback: Callable[[], Any], callback_group: Any = None) -> Any:
    """A timer on the steady clock. Why: with ``use_sim_time`` a node's own clock is the player's ``/clock``,
    which pauses while the lossless player waits and stops at the end of a bag; status reports, the map's
    publishing and the recorder's stop checks must go on in wall time (stamps stay in the data's time)."""
    from rclpy.clock import Clock, ClockType

    return node.create_timer(period_s, callback, callback_group=callback_group,
                             clock=Clock(clock_type=ClockType.STEADY_TIME))


def guarded(node: Any, counters: Counters, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    """Wrap a timer / subscription callback: an exception is logged (throttled) and counted as
    ``error_<name>`` instead of escaping into the executor (which would end ``spin``)."""

    def wrapper(*args: Any, **kwargs: Any) -> Any:
        try:
            return fn(*args, **kwargs)
        except Exception as e:
            if is_shutdown_error(node, e):
                return None  # a callback still running while the node is destroyed: shutdown, not an error
            counters.inc(f"error_{name}")
            node.get_logger().error(f"{name} failed: {type(e).__name__}: {e}", throttle_duration_sec=5.0)
            return None

    wrapper.__name__ = getattr(fn, "__name__", name)
    return wrapper


class ProcessStop:
    """The stop request of a node process: SIGINT or SIGTERM (the launchers send SIGINT, then SIGTERM and SIGKILL
    after a grace period).

    The handlers are this class's, not rclpy's (``SignalHandlerOptions.NO``): rclpy's shuts the context down at
    once, under worker threads that still publish or wait, and under the executor building its wait set. What a
    signal does depends on the phase:

    - ``import`` (the node module is being imported, nothing to clean up yet): exit 0 at once;
    - ``start-up`` (``rclpy.init`` and building the nodes): raise KeyboardInterrupt once, so a slow model load is
      given up; :func:`run_node` then cleans up and exits 0;
    - ``running``: only set :attr:`event`; the main loop sees it, stops the nodes' threads, destroys the nodes
      and shuts rclpy down, in that order. A SIGTERM after a first signal (the launcher escalating because the
      shutdown takes too long) exits 1 at once.
    """

    def __init__(self) -> None:
        self.event = threading.Event()
        self.signal: int | None = None
        self.phase = "running"

    @property
    def requested(self) -> bool:
        return self.event.is_set()

    @property
    def reason(self) -> str:
        """The first signal's name ('SIGINT'), or '' before any."""
        return "" if self.signal is None else signal.Signals(self.signal).name

    def install(self, phase: str) -> None:
        """Handle SIGINT and SIGTERM from now on, as ``phase`` says (installed even where the parent ignored
        SIGINT, e.g. a background job of a shell: the launcher stops its nodes with it)."""
        self.phase = phase
        for s in (signal.SIGINT, signal.SIGTERM):
            signal.signal(s, self._on_signal)

    def _on_signal(self, signum: int, _frame: Any) -> None:
        first = self.signal is None
        self.signal = signum if first else self.signal
        self.event.set()
        if self.phase == "import":
            _exit_now(0)
        elif self.phase == "start-up":
            self.phase = "running"
            raise KeyboardInterrupt
        elif not first and signum == signal.SIGTERM:
            print(f"[scim_ros] {signal.Signals(signum).name} while stopping: exiting now", file=sys.stderr)
            _exit_now(1)


# the process's one stop request (signals are per process); run_node uses it, the node package installs its
# handlers early (``scim_ros.ros.nodes``)
STOP = ProcessStop()


def _exit_now(code: int) -> None:
    """Exit without the interpreter's finalisation (which can abort in a thread still inside torch / Open3D)."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: S110 - a closed pipe: nothing to flush into
            pass
    os._exit(code)


def run_node(factory: Callable[[], Any], args: list[str] | None = None, threads: int = 2) -> int:
    """``main()`` of every node process: own signal handlers (:class:`ProcessStop`), ``rclpy.init``, the node(s)
    from ``factory``, a multi-threaded executor spun until a stop, then an orderly shutdown. Returns the exit
    code: 1 when start-up failed, else the largest ``exit_code`` of the nodes (0 for a stop by signal).

    ``factory`` returns a node or a list of nodes (a composition in one process). A node may define ``close()``
    (set its threads' stop and join them, each within :data:`JOIN_TIMEOUT_S`), ``done`` (a threading.Event:
    spinning stops when it is set, e.g. the trainer or the player after its job) and ``exit_code``.

    Shutdown: the nodes are closed in reverse order (a node may use those made before it, as discovery uses
    mapping and rendering), then the executor is shut down, the nodes destroyed and rclpy shut down. A thread
    that outlived its bound cannot publish into the destroyed nodes (:func:`publish` drops), and the process
    then ends without the interpreter's finalisation.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    keep_freed_memory()
    stop = STOP
    stop.install("start-up")
    nodes: list[Any] = []
    executor: Any = None
    code = 0
    try:
        rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
        made = factory()
        nodes = list(made) if isinstance(made, (list, tuple)) else [made]
        executor = MultiThreadedExecutor(num_threads=max(2, int(threads)))
        for n in nodes:
            executor.add_node(n)
        stop.phase = "running"
        events = [n.done for n in nodes if isinstance(getattr(n, "done", None), threading.Event)]
        while not stop.requested and rclpy.ok() and not any(e.is_set() for e in events):
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as e:
        # after a signal, an error of the start-up is its consequence (a library may turn the KeyboardInterrupt
        # of an interrupted import into an ImportError): a stop, not a failure
        if not stop.requested:
            print(f"[scim_ros] fatal: {type(e).__name__}: {e}", file=sys.stderr)
            code = 1
    finally:
        stop.phase = "running"
        code = max(code, _shut_down(nodes, executor))
    if any(t.is_alive() for t in threading.enumerate() if t is not threading.main_thread() and t.daemon):
        _exit_now(code)
    return code


def _shut_down(nodes: list[Any], executor: Any) -> int:
    """Close the nodes (last made first), shut the executor down, destroy the nodes, shut rclpy down; the
    largest ``exit_code`` of the nodes (1 when a close failed)."""
    import rclpy

    code = 0
    for n in reversed(nodes):
        close = getattr(n, "close", None)
        try:
            if callable(close):
                close()
        except Exception as e:
            print(f"[scim_ros] closing {n.get_name()} failed: {type(e).__name__}: {e}", file=sys.stderr)
            code = 1
        code = max(code, int(getattr(n, "exit_code", 0) or 0))
    if executor is not None:
        executor.shutdown(timeout_sec=1.0)
    for n in nodes:
        try:
            n.destroy_node()
        except Exception:  # noqa: S110 - destroyed already
            pass
    rclpy.try_shutdown()
    return code
