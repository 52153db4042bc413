"""The one place where numpy arrays and ROS messages are converted into each other.

Readers are duck-typed: they take rclpy messages (``sensor_msgs.msg.Image``) and the
dataclasses of ``rosbags`` alike, so the online nodes and the offline bag tools share them.
Writers build messages of a *backend*: ``"rclpy"`` (for publishing) or ``"rosbags"`` (for
writing bags without ROS); ``"auto"`` picks rclpy where it imports.

Every reader rejects a malformed message with :class:`ConversionError`, naming the field
and what is wrong, instead of returning garbage arrays.
"""

from __future__ import annotations

import functools
import types
from typing import Any

import numpy as np

from scim_ros.data import images
from scim_ros.errors import ConversionError

__all__ = [
    "ConversionError", "msg_types", "stamp_to_ns", "ns_to_stamp", "make_header",
    "image_to_numpy", "image_to_rgb", "image_to_depth", "numpy_to_image", "intrinsics_problem",
    "camera_info_to_intrinsics", "make_camera_info",
    "pose_to_matrix", "transform_to_matrix", "matrix_to_pose_stamped", "matrix_to_odometry", "matrix_to_tf_message",
    "OPTICAL_IN_BODY", "OPTICAL_IN_BODY_INV",
    "pointcloud2_to_arrays", "arrays_to_pointcloud2", "pointcloud2_layout", "pack_rgb", "unpack_rgb",
    "IMAGE_ENCODINGS",
]


# encoding -> (numpy dtype, channels); 32FC(n) / 32SC(n) are handled by pattern below.
IMAGE_ENCODINGS: dict[str, tuple[str, int]] = {
    "rgb8": ("uint8", 3),
    "bgr8": ("uint8", 3),
    "rgba8": ("uint8", 4),
    "bgra8": ("uint8", 4),
    "mono8": ("uint8", 1),
    "8UC1": ("uint8", 1),
    "8UC3": ("uint8", 3),
    "mono16": ("uint16", 1),
    "16UC1": ("uint16", 1),
    "32FC1": ("float32", 1),
    "32SC1": ("int32", 1),
}


def _encoding_info(encoding: str) -> tuple[np.dtype, int]:
    if encoding in IMAGE_ENCODINGS:
        dt, ch = IMAGE_ENCODINGS[encoding]
        return np.dtype(dt), ch
    for prefix, dt in (("32FC", "float32"), ("32SC", "int32"), ("16UC", "uint16"), ("8UC", "uint8")):
        if encoding.startswith(prefix):
            rest = encoding[len(prefix):].strip("()")
            if rest.isdigit() and int(rest) > 0:
                return np.dtype(dt), int(rest)
    raise ConversionError(f"Image.encoding {encoding!r} is not supported "
                          f"(supported: {', '.join(IMAGE_ENCODINGS)}, 32FC(n), 32SC(n))")


@functools.lru_cache(maxsize=2)
def _rosbags_types() -> types.SimpleNamespace:
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY) if hasattr(Stores, "ROS2_JAZZY") else get_typestore(Stores.LATEST)
    t = ts.types
    return types.SimpleNamespace(
        typestore=ts,
        Time=t["builtin_interfaces/msg/Time"],
        Header=t["std_msgs/msg/Header"],
        Image=t["sensor_msgs/msg/Image"],
        CameraInfo=t["sensor_msgs/msg/CameraInfo"],
        RegionOfInterest=t["sensor_msgs/msg/RegionOfInterest"],
        PointField=t["sensor_msgs/msg/PointField"],
        PointCloud2=t["sensor_msgs/msg/PointCloud2"],
        Pose=t["geometry_msgs/msg/Pose"],
        PoseStamped=t["geometry_msgs/msg/PoseStamped"],
        PoseWithCovariance=t["geometry_msgs/msg/PoseWithCovariance"],
        Twist=t["geometry_msgs/msg/Twist"],
        TwistWithCovariance=t["geometry_msgs/msg/TwistWithCovariance"],
        Vector3=t["geometry_msgs/msg/Vector3"],
        Point=t["geometry_msgs/msg/Point"],
        Quaternion=t["geometry_msgs/msg/Quaternion"],
        Odometry=t["nav_msgs/msg/Odometry"],
        String=t["std_msgs/msg/String"],
        Transform=t["geometry_msgs/msg/Transform"],
        TransformStamped=t["geometry_msgs/msg/TransformStamped"],
        TFMessage=t["tf2_msgs/msg/TFMessage"],
    )


@functools.lru_cache(maxsize=2)
def _rclpy_types() -> types.SimpleNamespace:
    from builtin_interfaces.msg import Time
    from geometry_msgs.msg import (
        Point,
        Pose,
        PoseStamped,
        PoseWithCovariance,
        Quaternion,
        Transform,
        TransformStamped,
        Twist,
        TwistWithCovariance,
        Vector3,
    )
    from nav_msgs.msg import Odometry
    from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField, RegionOfInterest
    from std_msgs.msg import Header, String

    try:  # geometry2's tf2_msgs: in every full ROS install, not among the PyPI wheels
        from tf2_msgs.msg import TFMessage
    except ImportError:
        TFMessage = None
    return types.SimpleNamespace(
        typestore=None, Time=Time, Header=Header, Image=Image, CameraInfo=CameraInfo,
        RegionOfInterest=RegionOfInterest, PointField=PointField, PointCloud2=PointCloud2,
        Pose=Pose, PoseStamped=PoseStamped, PoseWithCovariance=PoseWithCovariance, Twist=Twist,
        TwistWithCovariance=TwistWithCovariance, Vector3=Vector3, Point=Point, Quaternion=Quaternion,
        Odometry=Odometry, String=String, Transform=Transform, TransformStamped=TransformStamped,
        TFMessage=TFMessage,
    )


def msg_types(backend: str = "auto") -> types.SimpleNamespace:
    """Message classes of a backend: ``rclpy``, ``rosbags`` or ``auto`` (rclpy when it imports)."""
    if backend == "rosbags":
        return _rosbags_types()
    if backend == "rclpy":
        return _rclpy_types()
    if backend == "auto":
        try:
            return _rclpy_types()
        except ImportError:
            return _rosbags_types()
    raise ValueError(f"backend must be 'rclpy', 'rosbags' or 'auto', not {backend!r}")


def _is_rosbags(t: types.SimpleNamespace) -> bool:
    return t.typestore is not None


# ---------------------------------------------------------------------------------------------
# Header / time
def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` to integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def ns_to_stamp(ns: int, backend: str = "auto") -> Any:
    t = msg_types(backend)
    return t.Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def make_header(stamp_ns: int, frame_id: str, backend: str = "auto") -> Any:
    t = msg_types(backend)
    return t.Header(stamp=ns_to_stamp(stamp_ns, backend), frame_id=frame_id)


def _copy_header(header: Any, backend: str) -> Any:
    if header is None:
        return make_header(0, "", backend)
    return make_header(stamp_to_ns(header.stamp), str(header.frame_id), backend)


# ---------------------------------------------------------------------------------------------
# Image
def image_to_numpy(msg: Any, expect: str | tuple[str, ...] | None = None) -> np.ndarray:
    """Image message to an array ``H x W`` (one channel) or ``H x W x C``.

    ``expect`` limits the accepted encodings. The array is a copy (safe to keep).
    """
    enc = str(msg.encoding)
    if expect is not None:
        allowed = (expect,) if isinstance(expect, str) else tuple(expect)
        if enc not in allowed:
            raise ConversionError(f"Image.encoding is {enc!r}, expected one of {allowed}")
    dtype, ch = _encoding_info(enc)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    if h <= 0 or w <= 0:
        raise ConversionError(f"Image size {w}x{h} is empty")
    row = w * ch * dtype.itemsize
    if step < row:
        raise ConversionError(f"Image.step {step} is smaller than width*channels*bytes = {row} "
                              f"({w} x {ch} x {dtype.itemsize}, encoding {enc})")
    data = msg.data
    buf = np.frombuffer(bytes(data) if not isinstance(data, (bytes, bytearray, memoryview, np.ndarray))
                        else data, dtype=np.uint8)
    if buf.size != step * h:
        raise ConversionError(f"Image.data has {buf.size} bytes, expected step*height = {step}*{h} = {step * h}")
    rows = buf.reshape(h, step)[:, :row]
    big = bool(msg.is_bigendian)
    dt = dtype.newbyteorder(">" if big else "<") if dtype.itemsize > 1 else dtype
    arr = np.ascontiguousarray(rows).view(dt).reshape(h, w, ch).astype(dtype, copy=True)
    return arr[..., 0] if ch == 1 else arr


def image_to_rgb(msg: Any) -> np.ndarray:
    """Colour message (rgb8, bgr8, rgba8, bgra8) -> H x W x 3 RGB uint8 (:mod:`scim_ros.data.images`)."""
    return images.color_to_rgb(image_to_numpy(msg, expect=images.COLOR_ENCODINGS), str(msg.encoding))


def image_to_depth(msg: Any) -> np.ndarray:
    """Depth message (16UC1 / mono16 mm, 32FC1 m) -> float32 metres, invalid values 0 (:mod:`scim_ros.data.images`)."""
    return images.depth_to_metres(image_to_numpy(msg, expect=images.DEPTH_ENCODINGS))


def numpy_to_image(arr: np.ndarray, encoding: str, header: Any = None, backend: str = "auto") -> Any:
    """Array to an Image message of ``encoding`` (dtype and channels must match it)."""
    dtype, ch = _encoding_info(encoding)
    a = np.asarray(arr)
    if a.ndim == 2:
        a = a[..., None]
    if a.ndim != 3 or a.shape[2] != ch:
        raise ConversionError(f"array of shape {np.shape(arr)} does not fit encoding {encoding} ({ch} channels)")
    if a.dtype != dtype:
        if np.issubdtype(dtype, np.integer) and np.issubdtype(a.dtype, np.integer):
            info = np.iinfo(dtype)
            if a.size and (a.min() < info.min or a.max() > info.max):
                raise ConversionError(f"values {a.min()}..{a.max()} do not fit {encoding} ({dtype})")
            a = a.astype(dtype)
        elif np.issubdtype(dtype, np.floating):
            a = a.astype(dtype)
        else:
            raise ConversionError(f"array dtype {a.dtype} does not fit encoding {encoding} ({dtype})")
    a = np.ascontiguousarray(a.astype(dtype.newbyteorder("<"), copy=False))
    t = msg_types(backend)
    h, w = a.shape[:2]
    data = a.reshape(-1).view(np.uint8)
    if not _is_rosbags(t):
        data = data.tobytes()
    return t.Image(header=_copy_header(header, backend), height=h, width=w, encoding=encoding,
                   is_bigendian=0, step=w * ch * dtype.itemsize, data=data)


# ---------------------------------------------------------------------------------------------
# CameraInfo
def intrinsics_problem(K: Any) -> str | None:
    """What is wrong with a 3x3 pinhole matrix (not 3x3, non-finite, fx or fy not > 0, last row not
    [0, 0, 1]), or None when it is usable."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        return f"intrinsics must be 3x3, got shape {K.shape}"
    if not np.all(np.isfinite(K)):
        return f"intrinsics have non-finite entries: {K.tolist()}"
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        return f"intrinsics need focal lengths fx, fy > 0, got fx={K[0, 0]:g}, fy={K[1, 1]:g}"
    if not np.allclose(K[2], [0.0, 0.0, 1.0]):
        return f"intrinsics last row must be [0, 0, 1], got {K[2].tolist()}"
    return None


def camera_info_to_intrinsics(msg: Any) -> tuple[np.ndarray, int, int]:
    """CameraInfo to ``(K 3x3 float64, width, height)``; rejects an empty or singular K."""
    k = np.asarray(msg.k, dtype=np.float64).reshape(-1)
    if k.size != 9:
        raise ConversionError(f"CameraInfo.k has {k.size} values, expected 9")
    K = k.reshape(3, 3)
    w, h = int(msg.width), int(msg.height)
    if intrinsics_problem(K) is not None:
        raise ConversionError(f"CameraInfo.k is not a valid pinhole matrix: {K.tolist()}")
    if w <= 0 or h <= 0:
        raise ConversionError(f"CameraInfo size {w}x{h} is empty")
    return K, w, h


def make_camera_info(K: np.ndarray, width: int, height: int, header: Any = None, backend: str = "auto") -> Any:
    t = msg_types(backend)
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    P = np.zeros((3, 4))
    P[:, :3] = K
    kwargs: dict[str, Any] = dict(
        header=_copy_header(header, backend), height=int(height), width=int(width),
        distortion_model="plumb_bob", d=np.zeros(5), k=K.reshape(-1), r=np.eye(3).reshape(-1),
        p=P.reshape(-1), binning_x=0, binning_y=0,
        roi=t.RegionOfInterest(x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )
    if not _is_rosbags(t):
        for key in ("d", "k", "r", "p"):
            kwargs[key] = [float(v) for v in kwargs[key]]
    return t.CameraInfo(**kwargs)


# ---------------------------------------------------------------------------------------------
# Poses
def quat_to_rot(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rot_to_quat(R: np.ndarray) -> tuple[float, float, float, float]:
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    return float(x), float(y), float(z), float(w)


def check_pose_matrix(T: np.ndarray, what: str = "pose", tol: float = 1e-3) -> np.ndarray:
    """Validate a 4x4 rigid transform (finite, orthonormal rotation, det +1, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ConversionError(f"{what} has shape {T.shape}, expected (4, 4)")
    if not np.all(np.isfinite(T)):
        raise ConversionError(f"{what} has non-finite values")
    R = T[:3, :3]
    err = np.abs(R @ R.T - np.eye(3)).max()
    if err > tol or abs(np.linalg.det(R) - 1.0) > tol:
        raise ConversionError(f"{what} rotation is not orthonormal (|R R^T - I| = {err:.2e})")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise ConversionError(f"{what} last row is {T[3].tolist()}, expected [0, 0, 0, 1]")
    return T


def pose_to_matrix(msg: Any) -> np.ndarray:
    """PoseStamped, Pose, PoseWithCovariance(Stamped) or Odometry to a 4x4 camera-to-world matrix."""
    pose = msg
    for _ in range(3):  # Odometry.pose.pose, PoseStamped.pose
        if hasattr(pose, "pose"):
            pose = pose.pose
    return _rigid(pose.position, pose.orientation, "pose", "orientation")


def transform_to_matrix(msg: Any) -> np.ndarray:
    """TransformStamped (or Transform) to a 4x4 matrix that maps points of ``child_frame_id`` into
    ``header.frame_id``: what ``tf2_ros.Buffer.lookup_transform(target, source, ...)`` returns is the
    pose of ``source`` in ``target`` (the camera-to-world pose for target = world, source = camera)."""
    tf = getattr(msg, "transform", msg)
    return _rigid(tf.translation, tf.rotation, "transform", "rotation")


def _rigid(p: Any, q: Any, what: str, rot_field: str) -> np.ndarray:
    """Translation + quaternion to a 4x4 matrix; rejects non-finite values and non-unit quaternions
    (a non-unit quaternion gives a non-orthonormal rotation)."""
    vals = np.array([p.x, p.y, p.z, q.x, q.y, q.z, q.w], dtype=np.float64)
    if not np.all(np.isfinite(vals)):
        raise ConversionError(f"{what} has non-finite values: {vals.tolist()}")
    n = np.linalg.norm(vals[3:])
    if abs(n - 1.0) > 1e-3:
        raise ConversionError(f"{what} {rot_field} is not a unit quaternion (norm {n:.6f})")
    T = np.eye(4)
    T[:3, :3] = quat_to_rot(*(vals[3:] / n))
    T[:3, 3] = vals[:3]
    return T


def _pose_msg(T: np.ndarray, backend: str) -> Any:
    t = msg_types(backend)
    T = check_pose_matrix(T)
    x, y, z, w = rot_to_quat(T[:3, :3])
    return t.Pose(position=t.Point(x=float(T[0, 3]), y=float(T[1, 3]), z=float(T[2, 3])),
                  orientation=t.Quaternion(x=x, y=y, z=z, w=w))


def matrix_to_pose_stamped(T: np.ndarray, header: Any = None, backend: str = "auto") -> Any:
    t = msg_types(backend)
    return t.PoseStamped(header=_copy_header(header, backend), pose=_pose_msg(T, backend))


def matrix_to_odometry(T: np.ndarray, header: Any = None, child_frame_id: str = "camera",
                       backend: str = "auto") -> Any:
    t = msg_types(backend)
    cov = np.zeros(36)
    if not _is_rosbags(t):
        cov = [0.0] * 36
    zero = t.Vector3(x=0.0, y=0.0, z=0.0)
    return t.Odometry(header=_copy_header(header, backend), child_frame_id=child_frame_id,
                      pose=t.PoseWithCovariance(pose=_pose_msg(T, backend), covariance=cov),
                      twist=t.TwistWithCovariance(twist=t.Twist(linear=zero, angular=zero), covariance=cov))


# REP 103: a camera's optical frame (z forward, x right, y down) in its body frame (x forward, y left, z up)
OPTICAL_IN_BODY = np.array([[0.0, 0.0, 1.0, 0.0],
                            [-1.0, 0.0, 0.0, 0.0],
                            [0.0, -1.0, 0.0, 0.0],
                            [0.0, 0.0, 0.0, 1.0]])
OPTICAL_IN_BODY_INV = OPTICAL_IN_BODY.T.copy()  # a rotation: its inverse is its transpose


def matrix_to_tf_message(T: np.ndarray, header: Any, child_frame_id: str, backend: str = "auto") -> Any:
    """``tf2_msgs/TFMessage`` with one transform ``header.frame_id`` -> ``child_frame_id`` (the camera pose)."""
    t = msg_types(backend)
    if t.TFMessage is None:
        raise ConversionError("tf2_msgs is not installed (it comes with a full ROS 2 install)")
    p = _pose_msg(T, backend)
    tf = t.Transform(translation=t.Vector3(x=p.position.x, y=p.position.y, z=p.position.z), rotation=p.orientation)
    return t.TFMessage(transforms=[t.TransformStamped(header=_copy_header(header, backend),
                                                      child_frame_id=str(child_frame_id), transform=tf)])


# ---------------------------------------------------------------------------------------------
# PointCloud2
_PF = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_PF_INV = {np.dtype(v).str[1:]: k for k, v in _PF.items()}


def pointcloud2_layout(fields: dict[str, np.dtype]) -> tuple[dict[str, int], int]:
    """Offsets and ``point_step`` of fields written in this order: each field sits at the next offset
    that is a multiple of its size (a float32 at a multiple of 4, a uint16 at a multiple of 2), and
    ``point_step`` is a multiple of 4 and of the largest field (padding bytes are zero).

    Why: RViz, PCL and Foxglove read the fields by offset, and the float32 ``rgb`` field by casting; an
    unaligned layout (the old 22-byte point with a float32 at offset 14) is what such readers get wrong."""
    offsets, end, widest = {}, 0, 4
    for name, dt in fields.items():
        size = np.dtype(dt).itemsize
        offsets[name] = -(-end // size) * size
        end = offsets[name] + size
        widest = max(widest, size)
    return offsets, -(-end // widest) * widest


def pack_rgb(colors: np.ndarray) -> np.ndarray:
    """``(N, 3)`` uint8 RGB to the float32 ``rgb`` field of RViz and PCL: the uint32 ``0x00RRGGBB``
    bit pattern stored in a float32 (RViz's "RGB8" colour transformer reads it)."""
    c = np.asarray(colors)
    if c.ndim != 2 or c.shape[1] != 3:
        raise ConversionError(f"PointCloud2 field 'rgb' needs (N, 3) colours, got shape {c.shape}")
    if c.dtype != np.uint8:
        if not np.issubdtype(c.dtype, np.integer) or (c.size and (c.min() < 0 or c.max() > 255)):
            raise ConversionError(f"PointCloud2 field 'rgb' needs uint8 colours 0..255, got {c.dtype}")
        c = c.astype(np.uint8)
    c = c.astype(np.uint32)
    return ((c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]).astype("<u4").view("<f4").astype(np.float32)


def unpack_rgb(rgb: np.ndarray) -> np.ndarray:
    """The float32 (or uint32) ``rgb`` field back to ``(N, 3)`` uint8 RGB (the inverse of :func:`pack_rgb`)."""
    v = np.asarray(rgb)
    if v.ndim != 1 or v.dtype.itemsize != 4 or v.dtype.kind not in "fui":
        raise ConversionError(f"PointCloud2 field 'rgb' must be a 1-D 4-byte field, got {v.dtype} {v.shape}")
    u = np.ascontiguousarray(v, dtype=v.dtype.newbyteorder("=")).view(np.uint32)  # the bits, not the value
    return np.stack([(u >> 16) & 0xFF, (u >> 8) & 0xFF, u & 0xFF], axis=1).astype(np.uint8)


def arrays_to_pointcloud2(fields: dict[str, np.ndarray], header: Any = None, backend: str = "auto") -> Any:
    """Named 1-D arrays of equal length (any numeric dtype of PointField) to a PointCloud2 (one row,
    little-endian), laid out by :func:`pointcloud2_layout`: every field aligned to its size, zero padding."""
    if not fields:
        raise ConversionError("PointCloud2 needs at least one field")
    arrays: dict[str, np.ndarray] = {}
    count = None
    for k, v in fields.items():
        if not isinstance(k, str) or not k:
            raise ConversionError(f"PointCloud2 field name {k!r} is not a non-empty string")
        a = np.asarray(v)
        if a.ndim != 1:
            raise ConversionError(f"PointCloud2 field {k!r} must be 1-D, got shape {a.shape}")
        if _PF_INV.get(a.dtype.str[1:]) is None:
            raise ConversionError(f"PointCloud2 field {k!r} has unsupported dtype {a.dtype}")
        if count is None:
            first, count = k, len(a)
        elif len(a) != count:
            raise ConversionError(f"PointCloud2 fields have different lengths: field {k!r} has {len(a)} points, "
                                  f"{first!r} has {count}")
        arrays[k] = a
    offsets, step = pointcloud2_layout({k: a.dtype for k, a in arrays.items()})
    dtype = np.dtype({"names": list(arrays), "formats": [a.dtype.newbyteorder("<") for a in arrays.values()],
                      "offsets": [offsets[k] for k in arrays], "itemsize": step})
    rec = np.zeros(count, dtype=dtype)  # zeros: the padding bytes are defined
    t = msg_types(backend)
    pfs = []
    for k, a in arrays.items():
        rec[k] = a
        pfs.append(t.PointField(name=k, offset=offsets[k], datatype=_PF_INV[a.dtype.str[1:]], count=1))
    data = rec.view(np.uint8).reshape(-1)
    if not _is_rosbags(t):
        data = data.tobytes()
    return t.PointCloud2(header=_copy_header(header, backend), height=1, width=count, fields=pfs,
                         is_bigendian=False, point_step=step, row_step=step * count, data=data, is_dense=True)


def pointcloud2_to_arrays(msg: Any) -> dict[str, np.ndarray]:
    """PointCloud2 to named arrays (copies; ``(N, count)`` for a field with ``count > 1``), for any field
    layout, padding and row padding. An inconsistent message (a field that overlaps another or ends
    beyond ``point_step``, a repeated name, a ``row_step`` or data size that does not fit) is a
    :class:`ConversionError` naming the field."""
    w, h, step, row_step = int(msg.width), int(msg.height), int(msg.point_step), int(msg.row_step)
    n = w * h
    if w < 0 or h < 0 or step < 0 or (n > 0 and step == 0):
        raise ConversionError(f"PointCloud2 size {w}x{h} with point_step {step} is invalid")
    if row_step < w * step:
        raise ConversionError(f"PointCloud2.row_step {row_step} is smaller than width*point_step = {w}*{step}")
    buf = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, (bytes, np.ndarray)) else msg.data, np.uint8)
    if buf.size != row_step * h and not (h == 1 and buf.size == n * step):
        raise ConversionError(f"PointCloud2.data has {buf.size} bytes, expected row_step*height = {row_step}*{h} "
                              f"= {row_step * h} ({n} points x {step})")
    order = ">" if msg.is_bigendian else "<"
    names: list[str] = []
    formats: list[Any] = []
    offsets: list[int] = []
    spans: list[tuple[int, int, str]] = []
    for f in msg.fields:
        name, off, cnt, code = str(f.name), int(f.offset), int(f.count), int(f.datatype)
        if code not in _PF:
            raise ConversionError(f"PointCloud2 field {name!r} has unknown datatype {code}")
        if name in names:
            raise ConversionError(f"PointCloud2 field {name!r} appears twice")
        if cnt < 1:
            raise ConversionError(f"PointCloud2 field {name!r} has count {cnt}, expected >= 1")
        end = off + np.dtype(_PF[code]).itemsize * cnt
        if off < 0 or end > step:
            raise ConversionError(f"PointCloud2 field {name!r} (bytes {off}..{end}) does not fit point_step {step}")
        for a, b, other in spans:
            if off < b and a < end:
                raise ConversionError(f"PointCloud2 field {name!r} (bytes {off}..{end}) overlaps field "
                                      f"{other!r} (bytes {a}..{b})")
        spans.append((off, end, name))
        names.append(name)
        formats.append(order + _PF[code] if cnt == 1 else (order + _PF[code], cnt))
        offsets.append(off)
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": max(step, 1)})
    if n == 0:
        rec = np.zeros(0, dt)
    else:
        rows = buf.reshape(1, -1) if buf.size == n * step else buf.reshape(h, row_step)[:, : w * step]
        rec = np.ascontiguousarray(rows).reshape(-1).view(dt)
    return {k: np.array(rec[k]).astype(rec.dtype[k].base.newbyteorder("=")) for k in names}
