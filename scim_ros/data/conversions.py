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
    "pointcloud2_to_arrays", "arrays_to_pointcloud2", "IMAGE_ENCODINGS",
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


def arrays_to_pointcloud2(fields: dict[str, np.ndarray], header: Any = None, backend: str = "auto") -> Any:
    """Named 1-D arrays of equal length (any numeric dtype of PointField) to a PointCloud2."""
    if not fields:
        raise ConversionError("PointCloud2 needs at least one field")
    n = {len(np.asarray(v)) for v in fields.values()}
    if len(n) != 1:
        raise ConversionError(f"PointCloud2 fields have different lengths: {sorted(n)}")
    count = n.pop()
    dtype = np.dtype([(k, np.asarray(v).dtype.newbyteorder("<")) for k, v in fields.items()])
    rec = np.empty(count, dtype=dtype)
    t = msg_types(backend)
    pfs = []
    for k, v in fields.items():
        v = np.asarray(v)
        code = _PF_INV.get(v.dtype.str[1:])
        if code is None:
            raise ConversionError(f"PointCloud2 field {k!r} has unsupported dtype {v.dtype}")
        rec[k] = v
        pfs.append(t.PointField(name=k, offset=dtype.fields[k][1], datatype=code, count=1))
    data = rec.view(np.uint8).reshape(-1)
    if not _is_rosbags(t):
        data = data.tobytes()
    return t.PointCloud2(header=_copy_header(header, backend), height=1, width=count, fields=pfs,
                         is_bigendian=False, point_step=dtype.itemsize, row_step=dtype.itemsize * count,
                         data=data, is_dense=True)


def pointcloud2_to_arrays(msg: Any) -> dict[str, np.ndarray]:
    """PointCloud2 to named 1-D arrays (copies), for any field layout and padding."""
    n = int(msg.width) * int(msg.height)
    step = int(msg.point_step)
    buf = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, (bytes, np.ndarray)) else msg.data, np.uint8)
    if buf.size != n * step and buf.size != int(msg.row_step) * int(msg.height):
        raise ConversionError(f"PointCloud2.data has {buf.size} bytes, expected {n} points x {step}")
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if int(f.datatype) not in _PF:
            raise ConversionError(f"PointCloud2 field {f.name!r} has unknown datatype {f.datatype}")
        names.append(str(f.name))
        formats.append(order + _PF[int(f.datatype)] if int(f.count) == 1 else (order + _PF[int(f.datatype)], int(f.count)))
        offsets.append(int(f.offset))
    dt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    rec = buf[: n * step].view(dt)
    return {k: np.array(rec[k]) for k in names}
