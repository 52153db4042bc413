"""RGB-D scenes: ScanNet export folders, ScanNet ``.sens`` (SensorData v4) files, 7-Scenes folders.

Every reader yields :class:`Frame` objects in one convention (see docs/architecture.md, "Scenes"):
colour resized to the depth resolution (colour and depth treated as registered), depth in metres
with 0 = invalid, camera-to-world poses in the camera optical frame, NYU40 label ids.

Frames whose pose is not finite (ScanNet marks lost tracking with ``-inf``) are skipped and
counted in :attr:`Scene.skipped_invalid_pose`; they are never used silently.

Writers (:func:`write_export`, :func:`write_sens`) write to a temporary name and rename, so a
killed run never leaves a file or folder that looks complete.
"""

from __future__ import annotations

import io
import os
import re
import shutil
import struct
import tempfile
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
from PIL import Image

from scim_ros.data.atomic import atomic_write, atomic_write_bytes
from scim_ros.data.classes import NUM_CLASSES, NYU40_NAMES
from scim_ros.data.images import depth_to_metres, depth_to_mm
from scim_ros.data.stamps import absolute_stamp, index_stamp
from scim_ros.errors import SceneError, TruncatedSensError

__all__ = [
    "Frame", "Scene", "SceneError", "TruncatedSensError", "read_label_map", "write_export", "write_sens",
    "write_identity_label_map", "LABEL_MAP_NAME",
]

LABEL_MAP_NAME = "scannetv2-labels.combined.tsv"
SENS_VERSION = 4
COLOR_JPEG = 2
DEPTH_ZLIB_USHORT = 1
_HEADER_FRAME = struct.Struct("<16fQQQQ")  # camera_to_world, timestamp_color, timestamp_depth, sizes


@dataclass
class Frame:
    """One RGB-D frame in the project's convention (architecture.md, "Scenes")."""

    index: int                      # frame number in the scene
    stamp_ns: int                   # from .sens timestamps, else index at 30 Hz
    color: np.ndarray               # H x W x 3 uint8 RGB, resized to the depth resolution
    depth: np.ndarray               # H x W float32 metres, 0 = invalid
    pose: np.ndarray                # 4x4 float64 camera-to-world
    K: np.ndarray                   # 3x3 float64 intrinsics of colour == depth after resizing
    labels: np.ndarray | None = None     # H x W uint16 NYU40 ids, or None
    instances: np.ndarray | None = None  # H x W uint16 instance ids, or None


# --------------------------------------------------------------------------------------------- helpers

def scale_intrinsics(K: np.ndarray, src_wh: tuple[int, int], dst_wh: tuple[int, int]) -> np.ndarray:
    """Intrinsics of an image resized from ``src_wh`` to ``dst_wh`` (pixel-centre convention)."""
    sx, sy = dst_wh[0] / src_wh[0], dst_wh[1] / src_wh[1]
    K2 = np.array(K, dtype=np.float64, copy=True)[:3, :3]
    K2[0, 0] *= sx
    K2[1, 1] *= sy
    K2[0, 1] *= sx
    K2[0, 2] = (K2[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K2[1, 2] + 0.5) * sy - 0.5
    return K2


def _read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    if not path.is_file():
        raise SceneError(f"{path}: missing file")
    try:
        m = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise SceneError(f"{path}: not a numeric matrix ({e})") from None
    if m.shape != shape:
        raise SceneError(f"{path}: expected a {shape[0]}x{shape[1]} matrix, got {m.shape[0]}x{m.shape[1]}")
    return m


def _read_depth_png(path: Path) -> np.ndarray:
    """16-bit depth PNG as uint16; 8-bit or colour images are an error (they cannot hold mm)."""
    if not path.is_file():
        raise SceneError(f"{path}: missing depth image")
    try:
        with Image.open(path) as im:
            mode = im.mode
            a = np.asarray(im)
    except OSError as e:
        raise SceneError(f"{path}: unreadable depth image ({e})") from None
    if mode.startswith("I;16"):
        return a.astype(np.uint16, copy=False)
    if mode == "I" and a.ndim == 2 and (a.size == 0 or (a.min() >= 0 and a.max() <= 65535)):
        return a.astype(np.uint16)
    raise SceneError(
        f"{path}: depth must be a single-channel 16-bit PNG in millimetres, got PIL mode {mode!r} "
        f"(dtype {a.dtype}, shape {a.shape})"
    )


def _read_color(path: Path) -> Image.Image:
    if not path.is_file():
        raise SceneError(f"{path}: missing colour image")
    try:
        with Image.open(path) as im:
            return im.convert("RGB")
    except OSError as e:
        raise SceneError(f"{path}: unreadable colour image ({e})") from None


def _read_index_png(path: Path, what: str) -> np.ndarray:
    if not path.is_file():
        raise SceneError(f"{path}: missing {what} image")
    try:
        with Image.open(path) as im:
            a = np.asarray(im)
    except OSError as e:
        raise SceneError(f"{path}: unreadable {what} image ({e})") from None
    if a.ndim != 2:
        raise SceneError(f"{path}: {what} image must be single-channel, got shape {a.shape}")
    return a.astype(np.int64)


def _resize_nearest(a: np.ndarray, wh: tuple[int, int]) -> np.ndarray:
    h, w = a.shape
    if (w, h) == wh:
        return a
    ys = np.minimum(((np.arange(wh[1]) + 0.5) * h / wh[1]).astype(np.int64), h - 1)
    xs = np.minimum(((np.arange(wh[0]) + 0.5) * w / wh[0]).astype(np.int64), w - 1)
    return a[ys[:, None], xs[None, :]]


def _resize_color(im: Image.Image, wh: tuple[int, int]) -> np.ndarray:
    if im.size != wh:
        im = im.resize(wh, Image.BILINEAR)
    return np.asarray(im, dtype=np.uint8).copy()


def _pose_ok(pose: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(pose)))


def read_label_map(path: Path) -> np.ndarray:
    """ScanNet ``scannetv2-labels.combined.tsv`` -> lookup table raw id -> NYU40 id (uint16).

    Duplicate raw ids (107, 188, 385 in the official table) keep the LAST row, like ScanNet's reader
    (it builds a dict row by row). Raw ids not in the table map to 0 (ignore).
    """
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: missing label map")
    mapping: dict[int, int] = {}
    with open(path, encoding="utf-8") as f:
        header = f.readline().rstrip("\n").split("\t")
        try:
            c_id, c_nyu = header.index("id"), header.index("nyu40id")
        except ValueError:
            raise SceneError(f"{path}: label map header must contain 'id' and 'nyu40id', got {header}") from None
        for lineno, line in enumerate(f, start=2):
            cols = line.rstrip("\n").split("\t")
            if len(cols) <= max(c_id, c_nyu) or not cols[c_id].strip():
                continue
            try:
                raw, nyu = int(cols[c_id]), int(cols[c_nyu] or 0)
            except ValueError:
                raise SceneError(f"{path}:{lineno}: non-integer id/nyu40id {cols[c_id]!r}/{cols[c_nyu]!r}") from None
            if not 0 <= nyu <= NUM_CLASSES:
                raise SceneError(f"{path}:{lineno}: nyu40id {nyu} outside 0..{NUM_CLASSES}")
            mapping[raw] = nyu
    lut = np.zeros(max(mapping, default=0) + 1, dtype=np.uint16)
    for raw, nyu in mapping.items():
        if raw >= 0:
            lut[raw] = nyu
    return lut


def _apply_lut(raw: np.ndarray, lut: np.ndarray) -> np.ndarray:
    out = np.zeros(raw.shape, dtype=np.uint16)
    ok = (raw >= 0) & (raw < len(lut))
    out[ok] = lut[raw[ok]]
    return out


def write_identity_label_map(path: Path) -> None:
    """A tsv in ScanNet's layout mapping raw id i to NYU40 id i (used by synthetic scenes)."""
    lines = ["id\traw_category\tcategory\tcount\tnyu40id\teigen13id\tnyuClass\tnyu40class"]
    for i, name in enumerate(NYU40_NAMES, start=1):
        lines.append(f"{i}\t{name}\t{name}\t1\t{i}\t0\t{name}\t{name}")
    atomic_write_bytes(path, ("\n".join(lines) + "\n").encode())


def _numbered(folder: Path, suffix: str) -> dict[int, Path]:
    out: dict[int, Path] = {}
    if folder.is_dir():
        for p in folder.iterdir():
            m = re.fullmatch(r"(\d+)" + re.escape(suffix), p.name)
            if m:
                out[int(m.group(1))] = p
    return out


# --------------------------------------------------------------------------------------------- scene

class Scene:
    """A sequence of RGB-D frames; open with :meth:`Scene.open` (export folder, ``.sens``, 7-Scenes).

    Attributes: ``name``, ``K`` (3x3, colour intrinsics scaled to the depth resolution), ``width``,
    ``height`` (depth resolution), ``skipped_invalid_pose`` (frames dropped for non-finite poses),
    ``skipped_missing_depth`` (colour images without a depth image, never read; ``missing_depth`` their
    frame numbers), ``path``, ``kind`` (``"export"``, ``"sens"`` or ``"7scenes"``).
    """

    name: str
    K: np.ndarray
    width: int
    height: int
    skipped_invalid_pose: int
    missing_depth: tuple[int, ...] = ()

    @property
    def skipped_missing_depth(self) -> int:
        return len(self.missing_depth)
    path: Path
    kind: str

    @classmethod
    def open(cls, path: str | os.PathLike, label_map: str | os.PathLike | None = None,
             allow_truncated: bool = False) -> Scene:
        """Open a scene, detecting the layout.

        ``label_map``: ScanNet tsv for ``label-filt`` (default: inside the scene folder, then its parent).
        ``allow_truncated``: for a ``.sens`` that ends inside a frame, keep the intact frames before it
        (``truncated_at`` records where it broke) instead of raising :class:`TruncatedSensError`.
        """
        p = Path(path)
        if not p.exists():
            raise SceneError(f"{p}: no such scene file or folder")
        if p.is_file():
            if p.suffix != ".sens":
                raise SceneError(f"{p}: not a .sens file (a scene is an export folder, .sens file or 7-Scenes folder)")
            return _SensScene(p, allow_truncated=allow_truncated)
        if (p / "color").is_dir() and (p / "depth").is_dir():
            return _ExportScene(p, label_map=label_map)
        if any(p.glob("frame-*.depth.png")):
            return _SevenScenes(p)
        sens = sorted(p.glob("*.sens"))
        if len(sens) == 1:
            return _SensScene(sens[0], allow_truncated=allow_truncated)
        raise SceneError(
            f"{p}: unknown scene layout (expected color/ + depth/ folders, frame-*.depth.png files or one .sens file)"
        )

    def __len__(self) -> int:
        return len(self._indices)

    @property
    def indices(self) -> list[int]:
        """Frame numbers of the valid frames, in order."""
        return list(self._indices)

    def frames(self) -> Iterator[Frame]:  # pragma: no cover - overridden
        raise NotImplementedError

    def __iter__(self) -> Iterator[Frame]:
        return self.frames()

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(name={self.name!r}, frames={len(self)}, {self.width}x{self.height}, "
                f"skipped_invalid_pose={self.skipped_invalid_pose})")


class _ExportScene(Scene):
    """ScanNet SensReader export: color/, depth/, pose/, intrinsic/, optional label-filt/, instance-filt/."""

    kind = "export"

    def __init__(self, path: Path, label_map: str | os.PathLike | None = None):
        self.path = path
        self.name = path.name
        if label_map is not None and not Path(label_map).is_file():
            raise SceneError(f"label map {label_map} (given for {path}) does not exist")
        depth = _numbered(path / "depth", ".png")
        if not depth:
            raise SceneError(f"{path / 'depth'}: no <i>.png depth images")
        color = _numbered(path / "color", ".jpg") or _numbered(path / "color", ".png")
        missing_color = sorted(set(depth) - set(color))
        if missing_color:
            raise SceneError(f"{path / 'color'}: missing colour image for frame(s) {missing_color[:5]}")
        self.missing_depth = tuple(sorted(set(color) - set(depth)))
        self._color, self._depth = color, depth
        K_color = _read_matrix(path / "intrinsic" / "intrinsic_color.txt", (4, 4))[:3, :3]
        # Resolution from the first frame (ScanNet exports keep one resolution per stream).
        first = min(depth)
        d0 = _read_depth_png(depth[first])
        self.height, self.width = d0.shape
        with Image.open(color[first]) as im:
            self._color_wh = im.size
        self.K = scale_intrinsics(K_color, self._color_wh, (self.width, self.height))
        self._labels_dir = path / "label-filt" if (path / "label-filt").is_dir() else None
        self._inst_dir = path / "instance-filt" if (path / "instance-filt").is_dir() else None
        self._lut: np.ndarray | None = None
        self.label_map_path: Path | None = None
        if self._labels_dir is not None:
            tsv = self._find_label_map(label_map)
            self._lut = read_label_map(tsv)
            self.label_map_path = tsv
        self._stamps = self._read_stamps()
        self._poses: dict[int, np.ndarray] = {}
        self.skipped_invalid_pose = 0
        indices = []
        for i in sorted(depth):
            pose = _read_matrix(path / "pose" / f"{i}.txt", (4, 4))
            if not _pose_ok(pose):
                self.skipped_invalid_pose += 1
                continue
            self._poses[i] = pose
            indices.append(i)
        self._indices = indices

    def _find_label_map(self, label_map: str | os.PathLike | None) -> Path:
        candidates = [Path(label_map)] if label_map is not None else [
            self.path / LABEL_MAP_NAME, self.path.parent / LABEL_MAP_NAME]
        for c in candidates:
            if c.is_file():
                return c
        raise SceneError(
            f"{self.path}: has label-filt/ but no label map {LABEL_MAP_NAME} (looked for "
            + ", ".join(str(c) for c in candidates) + "); give it with --label-map TSV (label_map=PATH in Python)"
        )

    def _read_stamps(self) -> dict[int, int]:
        """Optional ``timestamps.txt`` (lines ``index stamp_ns``) written by :func:`write_export`."""
        f = self.path / "timestamps.txt"
        out: dict[int, int] = {}
        if f.is_file():
            for line in f.read_text().split("\n"):
                parts = line.split()
                if len(parts) == 2:
                    out[int(parts[0])] = int(parts[1])
        return out

    def frames(self) -> Iterator[Frame]:
        wh = (self.width, self.height)
        for i in self._indices:
            raw = _read_depth_png(self._depth[i])
            if raw.shape != (self.height, self.width):
                raise SceneError(f"{self._depth[i]}: depth is {raw.shape[1]}x{raw.shape[0]}, scene is "
                                 f"{self.width}x{self.height}")
            color = _resize_color(_read_color(self._color[i]), wh)
            labels = instances = None
            if self._labels_dir is not None:
                lab = _read_index_png(self._labels_dir / f"{i}.png", "label")
                labels = _resize_nearest(_apply_lut(lab, self._lut), wh)
            if self._inst_dir is not None:
                inst = _read_index_png(self._inst_dir / f"{i}.png", "instance")
                instances = _resize_nearest(inst, wh).astype(np.uint16)
            yield Frame(index=i, stamp_ns=absolute_stamp(self._stamps[i]) if i in self._stamps else index_stamp(i),
                        color=color,
                        depth=depth_to_metres(raw), pose=self._poses[i].copy(), K=self.K.copy(),
                        labels=labels, instances=instances)


class _SevenScenes(Scene):
    """Microsoft 7-Scenes sequence folder: frame-%06d.{color.jpg,depth.png,pose.txt}, camera-intrinsics.txt."""

    kind = "7scenes"

    def __init__(self, path: Path):
        self.path = path
        self.name = path.name
        self._depth = {int(m.group(1)): p for p in path.iterdir()
                       if (m := re.fullmatch(r"frame-(\d+)\.depth\.png", p.name))}
        colour = {int(m.group(1)) for p in path.iterdir() if (m := re.fullmatch(r"frame-(\d+)\.color\.jpg", p.name))}
        self.missing_depth = tuple(sorted(colour - set(self._depth)))
        intr = path / "camera-intrinsics.txt"
        self._K_color = _read_matrix(intr, (3, 3)) if intr.is_file() else np.array(
            [[585.0, 0, 320.0], [0, 585.0, 240.0], [0, 0, 1]])  # the dataset's published intrinsics
        first = min(self._depth)
        self.height, self.width = _read_depth_png(self._depth[first]).shape
        with Image.open(self._file(first, "color.jpg")) as im:
            cwh = im.size
        self.K = scale_intrinsics(self._K_color, cwh, (self.width, self.height))
        self.skipped_invalid_pose = 0
        self._poses: dict[int, np.ndarray] = {}
        self._indices = []
        for i in sorted(self._depth):
            pose = _read_matrix(self._file(i, "pose.txt"), (4, 4))
            if not _pose_ok(pose):
                self.skipped_invalid_pose += 1
                continue
            self._poses[i] = pose
            self._indices.append(i)

    def _file(self, i: int, suffix: str) -> Path:
        return self.path / f"frame-{i:06d}.{suffix}"

    def frames(self) -> Iterator[Frame]:
        wh = (self.width, self.height)
        for i in self._indices:
            raw = _read_depth_png(self._depth[i])
            color = _resize_color(_read_color(self._file(i, "color.jpg")), wh)
            yield Frame(index=i, stamp_ns=index_stamp(i), color=color, depth=depth_to_metres(raw),
                        pose=self._poses[i].copy(), K=self.K.copy())


@dataclass
class _SensEntry:
    index: int
    offset: int          # file offset of the colour bytes
    color_size: int
    depth_size: int
    pose: np.ndarray
    stamp_us: int


class _SensScene(Scene):
    """ScanNet SensorData version 4 file, read streaming: open() scans frame headers with seeks only."""

    kind = "sens"

    def __init__(self, path: Path, allow_truncated: bool = False):
        self.path = path
        self.name = path.stem
        self.truncated_at: int | None = None
        size = path.stat().st_size
        with open(path, "rb") as f:
            hdr = self._read_header(f)
            self.num_frames_in_file = n = hdr["num_frames"]
            entries: list[_SensEntry] = []
            for i in range(n):
                pos = f.tell()
                buf = f.read(_HEADER_FRAME.size)
                if len(buf) < _HEADER_FRAME.size:
                    err = TruncatedSensError(path, i, n, f"frame header at byte {pos} cut after {len(buf)} bytes")
                    if not allow_truncated:
                        raise err
                    self.truncated_at = i
                    break
                vals = _HEADER_FRAME.unpack(buf)
                cs, ds = vals[18], vals[19]
                data_at = pos + _HEADER_FRAME.size
                if data_at + cs + ds > size:
                    err = TruncatedSensError(path, i, n, f"needs {cs + ds} data bytes at byte {data_at}, "
                                                         f"file has {size - data_at}")
                    if not allow_truncated:
                        raise err
                    self.truncated_at = i
                    break
                entries.append(_SensEntry(i, data_at, cs, ds, np.array(vals[:16], dtype=np.float64).reshape(4, 4),
                                          vals[16]))
                f.seek(cs + ds, os.SEEK_CUR)
        self._hdr = hdr
        self.width, self.height = hdr["depth_width"], hdr["depth_height"]
        self.K = scale_intrinsics(hdr["intrinsic_color"][:3, :3], (hdr["color_width"], hdr["color_height"]),
                                  (self.width, self.height))
        self.K_depth = hdr["intrinsic_depth"][:3, :3].copy()
        self.sensor_name = hdr["sensor_name"]
        self.depth_shift = hdr["depth_shift"]
        self._use_stamps = any(e.stamp_us for e in entries)
        self.skipped_invalid_pose = sum(not _pose_ok(e.pose) for e in entries)
        self._entries = [e for e in entries if _pose_ok(e.pose)]
        self._indices = [e.index for e in self._entries]

    def _read_header(self, f: BinaryIO) -> dict:
        def need(n: int, what: str) -> bytes:
            b = f.read(n)
            if len(b) < n:
                raise SceneError(f"{self.path}: truncated .sens header (while reading {what})")
            return b

        (version,) = struct.unpack("<I", need(4, "version"))
        if version != SENS_VERSION:
            raise SceneError(f"{self.path}: SensorData version {version}, expected {SENS_VERSION}")
        (strlen,) = struct.unpack("<Q", need(8, "sensor name length"))
        if strlen > 1 << 16:
            raise SceneError(f"{self.path}: implausible sensor name length {strlen}")
        h: dict = {"sensor_name": need(strlen, "sensor name").decode("utf-8", "replace")}
        for key in ("intrinsic_color", "extrinsic_color", "intrinsic_depth", "extrinsic_depth"):
            h[key] = np.array(struct.unpack("<16f", need(64, key)), dtype=np.float64).reshape(4, 4)
        h["color_compression"], h["depth_compression"] = struct.unpack("<ii", need(8, "compression types"))
        h["color_width"], h["color_height"], h["depth_width"], h["depth_height"] = struct.unpack(
            "<IIII", need(16, "image sizes"))
        (h["depth_shift"],) = struct.unpack("<f", need(4, "depth shift"))
        (h["num_frames"],) = struct.unpack("<Q", need(8, "frame count"))
        if h["color_compression"] not in (0, 1, 2):
            raise SceneError(f"{self.path}: unsupported colour compression type {h['color_compression']}")
        if h["depth_compression"] not in (0, 1):
            raise SceneError(f"{self.path}: unsupported depth compression type {h['depth_compression']} "
                             "(supported: 0 raw_ushort, 1 zlib_ushort)")
        return h

    def frames(self) -> Iterator[Frame]:
        wh = (self.width, self.height)
        h = self._hdr
        with open(self.path, "rb") as f:
            for e in self._entries:
                f.seek(e.offset)
                cbytes = f.read(e.color_size)
                dbytes = f.read(e.depth_size)
                if len(cbytes) < e.color_size or len(dbytes) < e.depth_size:
                    raise TruncatedSensError(self.path, e.index, self.num_frames_in_file, "file shrank while reading")
                if h["color_compression"] == 0:
                    im = Image.fromarray(np.frombuffer(cbytes, np.uint8).reshape(h["color_height"], h["color_width"], 3))
                else:
                    try:
                        im = Image.open(io.BytesIO(cbytes)).convert("RGB")
                    except OSError as ex:
                        raise SceneError(f"{self.path}: frame {e.index}: undecodable colour image ({ex})") from None
                try:
                    draw = zlib.decompress(dbytes) if h["depth_compression"] == 1 else dbytes
                except zlib.error as ex:
                    raise SceneError(f"{self.path}: frame {e.index}: corrupt zlib depth ({ex})") from None
                if len(draw) != 2 * self.width * self.height:
                    raise SceneError(f"{self.path}: frame {e.index}: depth has {len(draw)} bytes, expected "
                                     f"{2 * self.width * self.height}")
                depth = np.frombuffer(draw, dtype="<u2").reshape(self.height, self.width)
                stamp = absolute_stamp(e.stamp_us * 1000) if self._use_stamps else index_stamp(e.index)
                yield Frame(index=e.index, stamp_ns=int(stamp), color=_resize_color(im, wh),
                            depth=depth_to_metres(depth, self.depth_shift), pose=e.pose.copy(), K=self.K.copy())


# --------------------------------------------------------------------------------------------- writers

def _mat4(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape == (4, 4):
        return K
    if K.shape != (3, 3):
        raise ValueError(f"intrinsics must be 3x3 or 4x4, got {K.shape}")
    M = np.eye(4)
    M[:3, :3] = K
    return M


def _encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb, dtype=np.uint8)).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def _save_png(path: Path, a: np.ndarray) -> None:
    Image.fromarray(a).save(path, format="PNG", compress_level=1)


def write_frame_files(folder: Path, frame: Frame, jpeg_quality: int = 92) -> None:
    """Write one frame's files into an export folder that is being built (no atomicity on its own)."""
    i = frame.index
    (folder / "color" / f"{i}.jpg").write_bytes(_encode_jpeg(frame.color, jpeg_quality))
    _save_png(folder / "depth" / f"{i}.png", depth_to_mm(frame.depth))
    np.savetxt(folder / "pose" / f"{i}.txt", np.asarray(frame.pose, dtype=np.float64), fmt="%.9f")
    if frame.labels is not None:
        (folder / "label-filt").mkdir(exist_ok=True)
        _save_png(folder / "label-filt" / f"{i}.png", np.asarray(frame.labels, dtype=np.uint16))
    if frame.instances is not None:
        (folder / "instance-filt").mkdir(exist_ok=True)
        _save_png(folder / "instance-filt" / f"{i}.png", np.asarray(frame.instances, dtype=np.uint16))


def begin_export(folder: Path) -> Path:
    """Create the temporary sibling folder an export is built in (see :func:`finish_export`)."""
    folder = Path(folder)
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{folder.name}.", suffix=".tmp", dir=folder.parent))
    for sub in ("color", "depth", "pose", "intrinsic"):
        (tmp / sub).mkdir()
    return tmp


def finish_export(tmp: Path, folder: Path, K_color: np.ndarray, K_depth: np.ndarray | None,
                  stamps: dict[int, int] | None = None, identity_label_map: bool = False) -> Path:
    """Write intrinsics (and the tsv) into ``tmp`` and rename it to ``folder`` (which must not exist)."""
    K_depth = K_color if K_depth is None else K_depth
    for name, K in (("intrinsic_color", K_color), ("intrinsic_depth", K_depth)):
        np.savetxt(tmp / "intrinsic" / f"{name}.txt", _mat4(K), fmt="%.6f")
    for name in ("extrinsic_color", "extrinsic_depth"):
        np.savetxt(tmp / "intrinsic" / f"{name}.txt", np.eye(4), fmt="%.6f")
    if stamps:
        (tmp / "timestamps.txt").write_text("".join(f"{i} {s}\n" for i, s in sorted(stamps.items())))
    if identity_label_map:
        write_identity_label_map(tmp / LABEL_MAP_NAME)
    folder = Path(folder)
    if folder.exists():
        shutil.rmtree(tmp, ignore_errors=True)
        raise SceneError(f"{folder}: already exists; not overwriting")
    os.rename(tmp, folder)
    return folder


def write_export(folder: str | os.PathLike, frames: Iterable[Frame], K_color: np.ndarray,
                 K_depth: np.ndarray | None = None, identity_label_map: bool = False,
                 jpeg_quality: int = 92) -> Path:
    """Write frames as a ScanNet export folder (built under a temporary name, then renamed).

    Colour is written at its own resolution; labels (NYU40 ids unless a tsv says otherwise) go to
    ``label-filt/``; ``identity_label_map`` adds a tsv mapping id i -> NYU40 i. Stamps that differ from
    index-at-30-Hz are kept in ``timestamps.txt``.
    """
    folder = Path(folder)
    if folder.exists():
        raise SceneError(f"{folder}: already exists; not overwriting")
    tmp = begin_export(folder)
    stamps: dict[int, int] = {}
    try:
        for fr in frames:
            write_frame_files(tmp, fr, jpeg_quality)
            if absolute_stamp(fr.stamp_ns) != index_stamp(fr.index):
                stamps[fr.index] = absolute_stamp(fr.stamp_ns)
        return finish_export(tmp, folder, K_color, K_depth, stamps, identity_label_map)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_sens(path: str | os.PathLike, frames: Iterable[Frame], K_color: np.ndarray,
               K_depth: np.ndarray | None = None, color_size: tuple[int, int] | None = None,
               depth_shift: float = 1000.0, sensor_name: str = "scim_ros", jpeg_quality: int = 92) -> Path:
    """Write a ScanNet SensorData v4 ``.sens`` file (jpeg colour, zlib_ushort depth), atomically.

    ``color_size`` (w, h) defaults to the first frame's colour size; every frame must match it and the
    depth size of the first frame. Stamps are written as microseconds (``stamp_ns // 1000``).
    """
    path = Path(path)
    K_depth = K_color if K_depth is None else K_depth
    path.parent.mkdir(parents=True, exist_ok=True)

    def write(f: BinaryIO) -> None:
        it = iter(frames)
        first = next(it, None)
        if first is None:
            raise ValueError(f"{path}: write_sens needs at least one frame")
        ch, cw = first.color.shape[:2]
        if color_size is not None:
            cw, ch = color_size
        dh, dw = first.depth.shape
        name = sensor_name.encode()
        f.write(struct.pack("<IQ", SENS_VERSION, len(name)) + name)
        for M in (_mat4(K_color), np.eye(4), _mat4(K_depth), np.eye(4)):
            f.write(struct.pack("<16f", *M.astype(np.float32).ravel()))
        f.write(struct.pack("<iiIIIIf", COLOR_JPEG, DEPTH_ZLIB_USHORT, cw, ch, dw, dh, depth_shift))
        count_at = f.tell()
        f.write(struct.pack("<Q", 0))
        n = 0
        for fr in (first, *it):
            n += _write_sens_frame(f, fr, (cw, ch), (dw, dh), depth_shift, jpeg_quality, path)
        f.write(struct.pack("<Q", 0))  # IMU frames
        f.seek(count_at)
        f.write(struct.pack("<Q", n))
    atomic_write(path, write, mode="w+b")
    return path


def _write_sens_frame(f: BinaryIO, fr: Frame, cwh: tuple[int, int], dwh: tuple[int, int], shift: float,
                      quality: int, path: Path) -> int:
    if fr.color.shape[:2] != (cwh[1], cwh[0]):
        raise ValueError(f"{path}: frame {fr.index} colour is {fr.color.shape[1]}x{fr.color.shape[0]}, "
                         f"file is {cwh[0]}x{cwh[1]}")
    if fr.depth.shape != (dwh[1], dwh[0]):
        raise ValueError(f"{path}: frame {fr.index} depth is {fr.depth.shape[1]}x{fr.depth.shape[0]}, "
                         f"file is {dwh[0]}x{dwh[1]}")
    cb = _encode_jpeg(fr.color, quality)
    db = zlib.compress(depth_to_mm(fr.depth, shift).astype("<u2").tobytes(), 6)
    stamp_us = int(fr.stamp_ns) // 1000
    f.write(_HEADER_FRAME.pack(*np.asarray(fr.pose, dtype=np.float32).ravel(), stamp_us, stamp_us, len(cb), len(db)))
    f.write(cb)
    f.write(db)
    return 1
