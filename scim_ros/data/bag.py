"""rosbag2 reading and writing without ROS (on ``rosbags``), and scene -> bag conversion.

Bags are rosbag2 folders (``metadata.yaml`` + one ``.mcap`` or ``.db3`` file) in metadata version 9,
the format of ROS 2 Jazzy, so ``ros2 bag info`` / ``ros2 bag play`` of a full ROS install read them.
Three guarantees matter to the rest of the project:

* **A bag that looks complete is complete.** :class:`BagWriter` builds the bag in a hidden temp
  folder next to the target (``.<name>.tmp-*/<name>/``) and renames it into place only after
  ``close()``; an existing bag is replaced (``force=True``) only after the new one is complete.
* **Recording survives a crash.** :class:`RecordingWriter` records into ``<name>.partial/<name>/``
  beside an ``INCOMPLETE`` marker; ``flush()`` (called periodically by the recorder node) writes
  every buffered message as a complete mcap chunk (or commits the sqlite3 transaction) and fsyncs.
  Only a clean ``close()`` writes ``metadata.yaml`` and renames the folder to ``<name>``. A recorder
  killed with SIGKILL leaves ``<name>.partial/`` (no ``metadata.yaml``, so no tool mistakes it for
  a bag); :func:`recover` turns it into a complete bag holding every message up to the last flush,
  and ``read_messages(..., allow_incomplete=True)`` reads it in place. (A killed mcap file has no
  summary/footer and its last chunk may be cut; a killed sqlite3 file has a hot journal that
  sqlite rolls back to the last commit.)
* **Bad bags fail loudly.** Truncated files, garbage ``metadata.yaml`` and missing files raise
  :class:`BagError` naming the bag and what is wrong.
"""

from __future__ import annotations

import json
import os
import shutil
import sqlite3
import struct
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from scim_ros.data.atomic import atomic_write_text
from scim_ros.data.images import depth_to_mm
from scim_ros.data.stamps import absolute_stamp
from scim_ros.errors import BagError, BagExistsError, IncompleteBagError

__all__ = [
    "BagError", "IncompleteBagError", "BagExistsError", "STORAGES", "TOPICS", "typestore", "default_qos",
    "BagWriter", "RecordingWriter", "recover", "RecoveryReport", "read_messages", "read_raw", "bag_info",
    "BagInfo", "convert_scene", "ConvertReport", "header_stamp_ns", "has_header", "partial_path",
]

STORAGES = ("mcap", "sqlite3")
METADATA_VERSION = 9  # rosbag2 of ROS 2 Jazzy (QoS profiles serialised as a YAML list of string enums)
INCOMPLETE = "INCOMPLETE"

# Topic contract of converted bags (docs/architecture.md).
TOPICS = {
    "color": ("/camera/color/image_raw", "sensor_msgs/msg/Image"),
    "camera_info": ("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo"),
    "depth": ("/camera/depth/image_raw", "sensor_msgs/msg/Image"),
    "pose": ("/camera/pose", "geometry_msgs/msg/PoseStamped"),
    "tf": ("/tf", "tf2_msgs/msg/TFMessage"),
    "tf_static": ("/tf_static", "tf2_msgs/msg/TFMessage"),
    "labels": ("/scim/gt/labels", "sensor_msgs/msg/Image"),
}


ROS_DISTRO = "jazzy"


def finish_metadata(bag_dir: Path) -> None:
    """What ``ros2 bag`` of Jazzy writes where the writer library puts its own values: ``ros_distro`` and an
    (empty) ``custom_data`` mapping rather than null."""
    path = Path(bag_dir) / "metadata.yaml"
    doc = yaml.safe_load(path.read_text())
    info = doc["rosbag2_bagfile_information"]
    info["ros_distro"] = ROS_DISTRO
    if info.get("custom_data") is None:
        info["custom_data"] = {}
    atomic_write_text(path, yaml.safe_dump(doc, sort_keys=False))


def typestore() -> Any:
    """The shared rosbags typestore (ROS 2 Jazzy) used by :mod:`scim_ros.data.conversions`."""
    from scim_ros.data.conversions import msg_types

    return msg_types("rosbags").typestore


def default_qos(depth: int = 10, transient_local: bool = False) -> Any:
    """The QoS profile recorded as ``offered_qos_profiles`` (reliable, keep-last), so ``ros2 bag play``
    republishes reliably."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    zero = QosTime(0, 0)
    return Qos(QosHistory.KEEP_LAST, int(depth), QosReliability.RELIABLE,
               QosDurability.TRANSIENT_LOCAL if transient_local else QosDurability.VOLATILE,
               zero, zero, QosLiveliness.AUTOMATIC, zero, False)


def partial_path(bag: str | os.PathLike) -> Path:
    """Where an unfinished recording of ``bag`` lives: ``<bag>.partial``."""
    p = Path(bag)
    return p.with_name(p.name + ".partial")


def header_stamp_ns(raw: bytes | memoryview) -> int:
    """Header stamp (ns) of a CDR message whose first field is a ``std_msgs/Header``.

    Reads bytes 4..12 (after the 4-byte CDR encapsulation header: int32 sec, uint32 nanosec), so
    nodes can match stamps without deserialising images.
    """
    if len(raw) < 12:
        raise BagError(f"message of {len(raw)} bytes is too short to hold a header stamp")
    little = raw[1] == 1  # CDR_LE = 00 01
    sec, nsec = struct.unpack("<iI" if little else ">iI", bytes(raw[4:12]))
    return sec * 1_000_000_000 + nsec


def has_header(msgtype: str) -> bool:
    try:
        first = typestore().get_msgdef(msgtype).fields[0]
    except Exception:  # unknown type or no fields
        return False
    return first[1][1] == "std_msgs/msg/Header" if isinstance(first[1], tuple) else False


def _storage_plugin(storage: str) -> Any:
    from rosbags.rosbag2 import StoragePlugin

    if storage not in STORAGES:
        raise BagError(f"storage must be one of {STORAGES}, not {storage!r}")
    return StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3


def _ensure_type(msgtype: str, msgdef: str | None = None) -> None:
    """Register ``msgtype`` in the typestore from its message definition when it is unknown."""
    ts = typestore()
    if msgtype in ts.types:
        return
    if not msgdef:
        raise BagError(f"message type {msgtype!r} is not in the ROS 2 Jazzy typestore and has no definition")
    from rosbags.typesys import get_types_from_msg

    try:
        ts.register(get_types_from_msg(msgdef, msgtype))
    except Exception as exc:  # the definition of another writer may use a format we cannot parse
        raise BagError(f"cannot register message type {msgtype!r} from its definition: {exc}") from exc


# ---------------------------------------------------------------------------------------------
# Writing
class BagWriter:
    """Atomic rosbag2 writer: the bag appears at ``path`` only once ``close()`` completed.

    >>> with BagWriter("bags/x") as w:
    ...     w.add_topic("/chatter", "std_msgs/msg/String")
    ...     w.write("/chatter", 0, msg)
    """

    def __init__(self, path: str | os.PathLike, storage: str = "mcap", force: bool = False,
                 custom_data: dict[str, str] | None = None, _workdir: Path | None = None) -> None:
        self.path = Path(path)
        self.storage = storage
        self.force = force
        self.custom_data = dict(custom_data or {})
        self._plugin = _storage_plugin(storage)
        self._conns: dict[str, Any] = {}
        self._types: dict[str, str] = {}
        self._writer: Any = None
        self._tmp: Path | None = None
        self._workdir = _workdir
        self.counts: dict[str, int] = {}
        self.closed = False

    # -- lifecycle
    def open(self) -> BagWriter:
        from rosbags.rosbag2 import Writer

        if not self.path.name or self.path.name in (".", ".."):
            raise BagError(f"bag path {str(self.path)!r} has no folder name")
        self._check_target()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self._workdir is None:
            self._tmp = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.tmp-", dir=self.path.parent))
            inner = self._tmp / self.path.name
        else:
            self._workdir.mkdir(parents=True, exist_ok=False)
            inner = self._workdir / self.path.name
        self._inner = inner
        self._writer = Writer(inner, version=METADATA_VERSION, storage_plugin=self._plugin)
        try:
            self._writer.open()
        except Exception as exc:
            self._cleanup()
            raise BagError(f"cannot create bag {self.path}: {exc}") from exc
        return self

    def _check_target(self) -> None:
        if self.path.exists() and not self.force:
            raise BagExistsError(f"bag {self.path} exists already; refusing to overwrite it (use force)")
        if self.path.exists() and not self.path.is_dir():
            raise BagError(f"target {self.path} exists and is not a bag folder")

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(self, exc_type: Any, exc: Any, tb: Any) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()

    # -- topics and messages
    def add_topic(self, topic: str, msgtype: str, qos: Any = None, msgdef: str | None = None) -> None:
        if self._writer is None:
            raise BagError(f"bag {self.path} is not open")
        if topic in self._conns:
            if self._types[topic] != msgtype:
                raise BagError(f"bag {self.path}: topic {topic} has type {self._types[topic]}, not {msgtype}")
            return
        _ensure_type(msgtype, msgdef)
        self._conns[topic] = self._writer.add_connection(
            topic, msgtype, typestore=typestore(), offered_qos_profiles=[qos or default_qos()])
        self._types[topic] = msgtype
        self.counts[topic] = 0

    def write(self, topic: str, stamp_ns: int, msg: Any) -> None:
        """Serialise a rosbags message object and write it (the topic is added on first use)."""
        msgtype = self._types.get(topic) or str(msg.__msgtype__)
        self.write_raw(topic, stamp_ns, typestore().serialize_cdr(msg, msgtype), msgtype)

    def write_raw(self, topic: str, stamp_ns: int, data: bytes | memoryview, msgtype: str | None = None) -> None:
        """Write CDR bytes (e.g. straight from a raw subscription)."""
        if topic not in self._conns:
            if msgtype is None:
                raise BagError(f"bag {self.path}: topic {topic} was not added and no type was given")
            self.add_topic(topic, msgtype)
        self._writer.write(self._conns[topic], int(stamp_ns), data)
        self.counts[topic] += 1

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())

    _what = "bag"

    def close(self) -> Path:
        """Finish the bag (metadata, index) and move it into place. Returns the bag path."""
        if self.closed:
            return self.path
        if self._writer is None:
            raise BagError(f"{self._what} {self.path} was never opened")
        try:
            for k, v in self.custom_data.items():
                self._writer.set_custom_data(str(k), str(v))
            self._writer.close()
            self._writer = None
            finish_metadata(self._inner)
            self._install(self._inner)
            self._after_install()
        except BaseException:
            self._close_failed()
            raise
        self.closed = True
        return self.path

    def _after_install(self) -> None:
        """Hook: what else a finished bag removes."""

    def _close_failed(self) -> None:
        """Hook: a failed close drops everything written (the target stays as it was)."""
        self.abort()

    def _install(self, inner: Path) -> None:
        """Rename the finished bag onto the target; an old bag is removed only after the swap."""
        old: Path | None = None
        if self.path.exists():
            if not self.force:
                raise BagExistsError(f"bag {self.path} appeared while writing; the new bag was not installed")
            old = Path(tempfile.mkdtemp(prefix=f".{self.path.name}.old-", dir=self.path.parent)) / "bag"
            os.replace(self.path, old)
        os.replace(inner, self.path)
        if old is not None:
            shutil.rmtree(old.parent, ignore_errors=True)
        self._cleanup()

    def abort(self) -> None:
        """Drop everything written; the target is left as it was."""
        if self._writer is not None:
            try:
                self._writer.abort()
            except Exception:  # noqa: S110 - the files are removed below anyway
                pass
            self._writer = None
        self._cleanup()

    def _cleanup(self) -> None:
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None


class RecordingWriter(BagWriter):
    """Crash-safe bag writer for live recording (see the module docstring).

    Messages are durable once :meth:`flush` returned; ``close()`` turns ``<bag>.partial/`` into
    ``<bag>``. ``flush_every_s`` makes :meth:`write_raw` flush by itself.
    """

    def __init__(self, path: str | os.PathLike, storage: str = "mcap", force: bool = False,
                 custom_data: dict[str, str] | None = None, flush_every_s: float = 1.0) -> None:
        self.partial = partial_path(path)
        super().__init__(path, storage, force, custom_data)
        self.flush_every_s = float(flush_every_s)
        self.flushed_messages = 0
        self._last_flush = time.monotonic()
        self._started = time.time()

    def open(self) -> RecordingWriter:
        if self.partial.exists():
            raise BagExistsError(f"an interrupted recording {self.partial} is in the way; recover() or remove it")
        self._check_target()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._workdir = self.partial
        super().open()
        self._check_internals()
        self._write_marker()
        return self

    def _check_internals(self) -> None:
        st = self._writer.storage
        ok = (hasattr(st, "close_chunk") and hasattr(st, "chunk") and hasattr(st, "bio")) if self.storage == "mcap" \
            else hasattr(st, "conn")
        if not ok:
            self.abort()
            raise BagError(f"recording {self.path}: this rosbags version's {self.storage} writer cannot be flushed")

    def _write_marker(self) -> None:
        info = {"bag": self.path.name, "storage": self.storage, "pid": os.getpid(), "started": self._started,
                "flushed_messages": self.flushed_messages, "flushed_at": time.time(),
                "note": "interrupted recording: scim_ros.data.bag.recover(<this folder>) makes a bag of "
                        "every message up to flushed_messages"}
        tmp = self.partial / (INCOMPLETE + ".tmp")
        tmp.write_text(json.dumps(info, indent=1))
        os.replace(tmp, self.partial / INCOMPLETE)

    def write_raw(self, topic: str, stamp_ns: int, data: bytes | memoryview, msgtype: str | None = None) -> None:
        super().write_raw(topic, stamp_ns, data, msgtype)
        if self.flush_every_s > 0 and time.monotonic() - self._last_flush >= self.flush_every_s:
            self.flush()

    def flush(self) -> None:
        """Make every message written so far durable (complete mcap chunk / sqlite commit + fsync)."""
        if self._writer is None:
            return
        st = self._writer.storage
        if self.storage == "mcap":
            if st.chunk.msgs:
                st.close_chunk()
            st.bio.flush()
            os.fsync(st.bio.fileno())
        else:
            st.conn.commit()
        self.flushed_messages = self.message_count
        self._last_flush = time.monotonic()
        self._write_marker()

    _what = "recording"

    def _after_install(self) -> None:
        shutil.rmtree(self.partial, ignore_errors=True)

    def _close_failed(self) -> None:
        """Keep the partial folder: it is recoverable."""

    def abort(self) -> None:
        """Stop without finishing; what was flushed stays recoverable in ``<bag>.partial``."""
        if self._writer is not None:
            try:
                self.flush()
            except Exception:  # noqa: S110 - best effort on the way out
                pass
            try:
                self._writer.abort()
            except Exception:  # noqa: S110
                pass
            self._writer = None


# ---------------------------------------------------------------------------------------------
# Salvaging interrupted recordings
def _rd_str(b: memoryview, o: int) -> tuple[str, int]:
    (n,) = struct.unpack_from("<I", b, o)
    return bytes(b[o + 4:o + 4 + n]).decode(), o + 4 + n


def _scan_mcap(path: Path) -> Iterator[tuple]:
    """Records of an mcap file that may be cut anywhere: yields ``("schema", id, name, encoding, data)``,
    ``("channel", id, schema_id, topic, encoding, metadata)`` and ``("message", channel_id, log_time, data)``
    from complete records only, and stops at the first incomplete or corrupt one."""
    with open(path, "rb") as f:
        buf = memoryview(f.read())
    if bytes(buf[:8]) != b"\x89MCAP0\r\n":
        raise BagError(f"{path} is not an mcap file (bad magic)")

    def records(b: memoryview, o: int, end: int) -> Iterator[tuple]:
        while o + 9 <= end:
            op = b[o]
            (n,) = struct.unpack_from("<Q", b, o + 1)
            if o + 9 + n > end:
                return  # cut here
            rec = b[o + 9:o + 9 + n]
            o += 9 + n
            if op == 0x03:
                (sid,) = struct.unpack_from("<H", rec, 0)
                name, p = _rd_str(rec, 2)
                enc, p = _rd_str(rec, p)
                (dn,) = struct.unpack_from("<I", rec, p)
                yield ("schema", sid, name, enc, bytes(rec[p + 4:p + 4 + dn]).decode())
            elif op == 0x04:
                cid, sid = struct.unpack_from("<HH", rec, 0)
                topic, p = _rd_str(rec, 4)
                enc, p = _rd_str(rec, p)
                (mn,) = struct.unpack_from("<I", rec, p)
                meta, q, mend = {}, p + 4, p + 4 + mn
                while q < mend:
                    k, q = _rd_str(rec, q)
                    v, q = _rd_str(rec, q)
                    meta[k] = v
                yield ("channel", cid, sid, topic, enc, meta)
            elif op == 0x05:
                cid, _seq, log_time, _pub = struct.unpack_from("<HIQQ", rec, 0)
                yield ("message", cid, log_time, bytes(rec[22:]))
            elif op == 0x06:
                _s, _e, usize, crc = struct.unpack_from("<QQQI", rec, 0)
                comp, p = _rd_str(rec, 28)
                (csize,) = struct.unpack_from("<Q", rec, p)
                data = bytes(rec[p + 8:p + 8 + csize])
                if len(data) != csize:
                    return
                if comp == "zstd":
                    try:
                        from compression import zstd  # type: ignore[import-not-found]
                    except ImportError:
                        from backports import zstd  # type: ignore[no-redef]
                    data = zstd.decompress(data)
                elif comp == "lz4":
                    import lz4.frame

                    data = lz4.frame.decompress(data)
                elif comp:
                    raise BagError(f"{path}: unsupported chunk compression {comp!r}")
                if len(data) != usize:
                    return
                if crc:
                    import zlib

                    if zlib.crc32(data) != crc:
                        return
                inner = memoryview(data)
                yield from records(inner, 0, len(inner))
            elif op == 0x02:  # footer: the file is complete
                return

    # header record: op 0x01 after the magic
    yield from records(buf, 8, len(buf))


@dataclass
class RecoveryReport:
    path: Path
    messages: int
    topics: dict[str, int]
    source: Path


def _salvage(partial: Path) -> tuple[str, Iterator[tuple[str, str, str | None, int, bytes]], dict[str, bool]]:
    """Storage kind, an iterator of ``(topic, msgtype, msgdef, stamp_ns, data)`` of a partial bag and, filled
    while it runs, whether each topic was recorded with transient-local QoS (its offered profile)."""
    latched: dict[str, bool] = {}
    files = sorted(p for p in partial.rglob("*") if p.suffix in (".mcap", ".db3"))
    if not files:
        raise BagError(f"interrupted recording {partial} holds no .mcap or .db3 file")
    f = files[0]
    if f.suffix == ".mcap":
        def it() -> Iterator[tuple[str, str, str | None, int, bytes]]:
            schemas: dict[int, tuple[str, str]] = {}
            chans: dict[int, tuple[str, str, str]] = {}
            for rec in _scan_mcap(f):
                if rec[0] == "schema":
                    schemas[rec[1]] = (rec[2], rec[4])
                elif rec[0] == "channel":
                    name, msgdef = schemas.get(rec[2], ("", ""))
                    chans[rec[1]] = (rec[3], name, msgdef)
                    latched[rec[3]] = "transient_local" in str((rec[5] or {}).get("offered_qos_profiles", ""))
                elif rec[0] == "message" and rec[1] in chans:
                    topic, msgtype, msgdef = chans[rec[1]]
                    yield topic, msgtype, msgdef, rec[2], rec[3]
        return "mcap", it(), latched

    def it_sql() -> Iterator[tuple[str, str, str | None, int, bytes]]:
        try:
            con = sqlite3.connect(f"file:{f}", uri=True)  # rolls a hot journal back to the last commit
            rows = list(con.execute("SELECT id, name, type, offered_qos_profiles FROM topics"))
            topics = {r[0]: (r[1], r[2]) for r in rows}
            latched.update({r[1]: "transient_local" in str(r[3] or "") for r in rows})
            defs = {}
            try:
                defs = {r[0]: r[1] for r in con.execute(
                    "SELECT topic_type, encoded_message_definition FROM message_definitions")}
            except sqlite3.Error:
                pass
            for tid, ts, data in con.execute("SELECT topic_id, timestamp, data FROM messages ORDER BY id"):
                name, typ = topics[tid]
                yield name, typ, defs.get(typ), int(ts), bytes(data)
            con.close()
        except sqlite3.Error as exc:
            raise BagError(f"interrupted recording {partial}: sqlite3 file {f.name} is unreadable: {exc}") from exc
    return "sqlite3", it_sql(), latched


def recover(partial: str | os.PathLike, out: str | os.PathLike | None = None, keep_partial: bool = False,
            force: bool = False) -> RecoveryReport:
    """Make a complete bag from an interrupted recording (``<bag>.partial``, or the bag path itself).

    Every message up to the recorder's last flush is kept, in recording order; the bag is written
    atomically at ``out`` (default: the bag the recording was meant to become) with
    ``custom_data.recovered_from``. The partial folder is removed afterwards unless ``keep_partial``.
    """
    p = Path(partial)
    if not p.name.endswith(".partial") and partial_path(p).exists():
        p = partial_path(p)
    if not p.is_dir():
        raise BagError(f"no interrupted recording at {p}")
    if not p.name.endswith(".partial") and (p / "metadata.yaml").exists():
        raise BagError(f"{p} is a complete bag: there is nothing to recover")
    target = Path(out) if out is not None else p.with_name(p.name[: -len(".partial")] if p.name.endswith(".partial")
                                                           else p.name + ".recovered")
    storage, msgs, latched = _salvage(p)
    counts: dict[str, int] = {}
    w = BagWriter(target, storage=storage, force=force,
                  custom_data={"recovered_from": p.name, "recovered_at": f"{time.time():.3f}"}).open()
    try:
        for topic, msgtype, msgdef, stamp, data in msgs:
            if topic not in counts:
                w.add_topic(topic, msgtype, qos=default_qos(transient_local=latched.get(topic, False)),
                            msgdef=msgdef or None)
                counts[topic] = 0
            w.write_raw(topic, stamp, data)
            counts[topic] += 1
        w.close()
    except BaseException:
        w.abort()
        raise
    if not keep_partial:
        shutil.rmtree(p, ignore_errors=True)
    return RecoveryReport(path=target, messages=sum(counts.values()), topics=counts, source=p)


# ---------------------------------------------------------------------------------------------
# Reading
@dataclass
class BagInfo:
    path: Path
    storage: str
    message_count: int
    start_ns: int
    duration_ns: int
    topics: dict[str, tuple[str, int]]  # name -> (type, count)
    metadata: dict[str, Any] = field(default_factory=dict)
    latched: frozenset[str] = frozenset()  # topics recorded with a transient-local offered QoS


def _open_reader(bag: Path) -> Any:
    from rosbags.rosbag2 import Reader

    if not bag.exists():
        if partial_path(bag).exists():
            raise IncompleteBagError(f"bag {bag} is an interrupted recording ({partial_path(bag)}); "
                                     f"use scim_ros.data.bag.recover() or allow_incomplete=True")
        raise BagError(f"bag {bag} does not exist")
    if not bag.is_dir():
        raise BagError(f"bag {bag} is not a rosbag2 folder")
    if (bag / INCOMPLETE).exists() or bag.name.endswith(".partial"):
        raise IncompleteBagError(f"bag {bag} is an interrupted recording; use recover() or allow_incomplete=True")
    try:
        reader = Reader(bag)
        reader.open()
    except Exception as exc:
        raise BagError(f"bag {bag} is unreadable: {exc}") from exc
    return reader


def bag_info(bag: str | os.PathLike) -> BagInfo:
    """Summary of a bag (topics, counts, time span, latched topics) and its raw ``metadata.yaml`` content."""
    from rosbags.interfaces import QosDurability

    path = Path(bag)
    reader = _open_reader(path)
    try:
        topics = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
        latched = frozenset(c.topic for c in reader.connections
                            if any(getattr(q, "durability", None) == QosDurability.TRANSIENT_LOCAL
                                   for q in getattr(c.ext, "offered_qos_profiles", None) or []))
        try:
            meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        except Exception:
            meta = {}
        return BagInfo(path=path, storage=str(meta.get("storage_identifier", "")), message_count=reader.message_count,
                       start_ns=reader.start_time if reader.message_count else 0, duration_ns=reader.duration,
                       topics=topics, metadata=meta, latched=latched)
    finally:
        reader.close()


def read_raw(bag: str | os.PathLike, topics: Iterable[str] | None = None,
             allow_incomplete: bool = False) -> Iterator[tuple[str, str, int, bytes]]:
    """``(topic, msgtype, stamp_ns, cdr_bytes)`` of a bag in time order (bag receive stamps).

    ``allow_incomplete`` also reads an interrupted recording (up to its last complete message).
    """
    path = Path(bag)
    want = set(topics) if topics is not None else None
    if allow_incomplete and (path.name.endswith(".partial") or (not path.exists() and partial_path(path).exists())):
        p = path if path.name.endswith(".partial") else partial_path(path)
        _, msgs, _latched = _salvage(p)
        for topic, msgtype, _d, stamp, data in msgs:
            if want is None or topic in want:
                yield topic, msgtype, stamp, data
        return
    reader = _open_reader(path)
    try:
        conns = [c for c in reader.connections if want is None or c.topic in want]
        if want is not None:
            missing = want - {c.topic for c in reader.connections}
            if missing:
                raise BagError(f"bag {path} has no topic {sorted(missing)} (topics: "
                               f"{sorted(c.topic for c in reader.connections)})")
        if not conns:
            return
        try:
            for conn, stamp, data in reader.messages(connections=conns):
                yield conn.topic, conn.msgtype, int(stamp), data if isinstance(data, bytes) else bytes(data)
        except BagError:
            raise
        except Exception as exc:
            raise BagError(f"bag {path} is corrupt: {exc}") from exc
    finally:
        reader.close()


def read_messages(bag: str | os.PathLike, topics: Iterable[str] | None = None,
                  allow_incomplete: bool = False) -> Iterator[tuple[str, str, int, Any]]:
    """``(topic, msgtype, stamp_ns, msg)`` with rosbags message objects (feed them to conversions)."""
    ts = typestore()
    for topic, msgtype, stamp, data in read_raw(bag, topics, allow_incomplete):
        try:
            msg = ts.deserialize_cdr(data, msgtype)
        except Exception as exc:
            raise BagError(f"bag {bag}: message on {topic} at {stamp} does not deserialise as {msgtype}: {exc}") from exc
        yield topic, msgtype, stamp, msg


# ---------------------------------------------------------------------------------------------
# Scene -> bag
@dataclass
class ConvertReport:
    path: Path
    frames: int
    skipped: dict[str, int]
    storage: str
    seconds: float
    topics: dict[str, int]
    has_labels: bool

    @property
    def skipped_total(self) -> int:
        return sum(self.skipped.values())


def convert_scene(scene_path: Any, out_bag: str | os.PathLike, storage: str = "mcap",
                  frame_id: str = "camera_color_optical_frame", world_frame: str = "map", force: bool = False,
                  max_frames: int | None = None, label_map: Any = None,
                  progress: Callable[[int], None] | None = None, body_frame: str = "camera_link") -> ConvertReport:
    """Convert a ScanNet export folder or ``.sens`` file (or an open ``Scene``) to a bag.

    Topics follow the topic contract: colour ``rgb8``, camera info, depth ``16UC1`` (mm), pose
    (``PoseStamped`` of ``frame_id`` in ``world_frame``) and, when the scene has labels, ``/scim/gt/labels``
    (``mono16`` NYU40). TF as a camera driver gives it (REP 103): ``/tf`` ``world_frame`` -> ``body_frame``
    (x forward, z up) for every pose and, once, transient-local, ``/tf_static`` ``body_frame`` -> ``frame_id``
    (the optical frame: z forward, x right), so tf2 gives the pose for ``frame_id``; an empty ``body_frame``
    writes ``/tf`` ``world_frame`` -> ``frame_id`` and no ``/tf_static``. Header and
    bag stamps are the frame's time (``scene.absolute_stamp``: never 0). Frames that cannot be
    converted (among them zero, NaN or non-pinhole intrinsics) are skipped and counted by reason
    (``report.skipped``), together with the frames the scene reader skipped: invalid poses, colour
    images without a depth image. A scene whose intrinsics are unusable is refused before anything is
    written. ``max_frames``: the first N convertible frames (None: all).
    """
    from scim_ros.data import conversions as cv

    t0 = time.perf_counter()
    out = Path(out_bag)
    if max_frames is not None and int(max_frames) < 1:
        raise BagError(f"max_frames must be >= 1 (None: all frames), got {max_frames}")
    if out.exists() and not force:
        raise BagExistsError(f"bag {out} exists already; refusing to overwrite it (use --force)")
    if isinstance(scene_path, (str, os.PathLike)):
        from scim_ros.data.scene import Scene

        try:
            scene = Scene.open(scene_path, label_map=label_map) if label_map is not None else Scene.open(scene_path)
        except FileNotFoundError as exc:
            raise BagError(f"scene {scene_path} cannot be opened: {exc}") from exc
    else:
        scene = scene_path
    scene_K = getattr(scene, "K", None)
    if scene_K is not None and cv.intrinsics_problem(scene_K) is not None:
        raise BagError(f"scene {getattr(scene, 'path', None) or scene_path}: {cv.intrinsics_problem(scene_K)}; "
                       "no bag written")
    skipped: dict[str, int] = {}
    has_labels = False
    frames = 0
    w = BagWriter(out, storage=storage, force=force,
                  custom_data={"scim.scene": str(getattr(scene, "name", "")), "scim.frame_id": frame_id}).open()
    try:
        for name, typ in (TOPICS["color"], TOPICS["camera_info"], TOPICS["depth"], TOPICS["pose"], TOPICS["tf"]):
            w.add_topic(name, typ, qos=default_qos(100) if name == TOPICS["tf"][0] else None)
        if body_frame:
            if body_frame in (frame_id, world_frame):
                raise BagError(f"body_frame {body_frame!r} must differ from frame_id and world_frame")
            w.add_topic(*TOPICS["tf_static"], qos=default_qos(1, transient_local=True))
        static_written = not body_frame
        for fr in scene.frames():
            if max_frames is not None and frames >= max_frames:
                break
            stamp = absolute_stamp(fr.stamp_ns)
            try:
                hdr = cv.make_header(stamp, frame_id, backend="rosbags")
                whdr = cv.make_header(stamp, world_frame, backend="rosbags")
                pose = cv.matrix_to_pose_stamped(fr.pose, whdr, backend="rosbags")
                color = np.asarray(fr.color)
                if color.ndim != 3 or color.shape[2] != 3 or color.dtype != np.uint8:
                    raise cv.ConversionError(f"colour is not H x W x 3 uint8: frame {fr.index} has {color.dtype} "
                                             f"{color.shape}")
                depth = np.asarray(fr.depth)
                if depth.shape != color.shape[:2]:
                    raise cv.ConversionError(f"depth and colour differ in size: frame {fr.index} has depth "
                                             f"{depth.shape}, colour {color.shape[:2]}")
                problem = cv.intrinsics_problem(fr.K)
                if problem is not None:
                    raise cv.ConversionError(f"invalid intrinsics: frame {fr.index}: {problem}")
                msgs = [
                    (TOPICS["color"][0], cv.numpy_to_image(color, "rgb8", hdr, backend="rosbags")),
                    (TOPICS["camera_info"][0], cv.make_camera_info(fr.K, color.shape[1], color.shape[0], hdr,
                                                                   backend="rosbags")),
                    (TOPICS["depth"][0], cv.numpy_to_image(depth_to_mm(depth), "16UC1", hdr, backend="rosbags")),
                    (TOPICS["pose"][0], pose),
                    (TOPICS["tf"][0],
                     cv.matrix_to_tf_message(np.asarray(fr.pose) @ cv.OPTICAL_IN_BODY_INV, whdr, body_frame,
                                             backend="rosbags") if body_frame else
                     cv.matrix_to_tf_message(fr.pose, whdr, frame_id, backend="rosbags")),
                ]
                if not static_written:
                    bhdr = cv.make_header(stamp, body_frame, backend="rosbags")
                    msgs.append((TOPICS["tf_static"][0],
                                 cv.matrix_to_tf_message(cv.OPTICAL_IN_BODY, bhdr, frame_id, backend="rosbags")))
                if getattr(fr, "labels", None) is not None:
                    msgs.append((TOPICS["labels"][0], cv.numpy_to_image(np.asarray(fr.labels, dtype=np.uint16),
                                                                         "mono16", hdr, backend="rosbags")))
            except (cv.ConversionError, ValueError) as exc:
                reason = type(exc).__name__ + ": " + str(exc).split(":")[0][:60]
                skipped[reason] = skipped.get(reason, 0) + 1
                continue
            if not has_labels and any(topic == TOPICS["labels"][0] for topic, _ in msgs):
                w.add_topic(*TOPICS["labels"])
                has_labels = True
            for topic, msg in msgs:
                if topic == TOPICS["labels"][0] and not has_labels:
                    continue
                w.write(topic, stamp, msg)
            static_written = True
            frames += 1
            if progress is not None:
                progress(frames)
        n_bad_pose = int(getattr(scene, "skipped_invalid_pose", 0) or 0)
        if n_bad_pose:
            skipped["invalid pose (scene reader)"] = n_bad_pose
        n_no_depth = int(getattr(scene, "skipped_missing_depth", 0) or 0)
        if n_no_depth:
            skipped["colour image without a depth image (scene reader)"] = n_no_depth
        if frames == 0:
            raise BagError(f"scene {getattr(scene, 'name', scene_path)} has no convertible frame "
                           f"(skipped: {skipped or 'none'}); no bag written")
        w.custom_data["scim.frames"] = str(frames)
        w.custom_data["scim.skipped"] = json.dumps(skipped)
        topics = dict(w.counts)
        w.close()
    except BaseException:
        w.abort()
        raise
    return ConvertReport(path=out, frames=frames, skipped=skipped, storage=storage,
                         seconds=time.perf_counter() - t0, topics=topics, has_labels=has_labels)
