"""numpy <-> ROS message round trips for both backends (rclpy, rosbags) and clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from scim_ros.data import conversions as cv

BACKENDS = ["rosbags", "rclpy"]
ENCODINGS = [
    ("rgb8", np.uint8, 3), ("bgr8", np.uint8, 3), ("mono8", np.uint8, 1), ("mono16", np.uint16, 1),
    ("16UC1", np.uint16, 1), ("32FC1", np.float32, 1), ("32SC1", np.int32, 1), ("32FC(8)", np.float32, 8),
    ("32FC3", np.float32, 3),
]


def _array(dtype: type, ch: int, rng: np.random.Generator, h: int = 7, w: int = 11) -> np.ndarray:
    shape = (h, w) if ch == 1 else (h, w, ch)
    if np.issubdtype(dtype, np.floating):
        return rng.normal(size=shape).astype(dtype)
    info = np.iinfo(dtype)
    return rng.integers(info.min, info.max, size=shape, dtype=dtype, endpoint=True)


def _serialise_roundtrip(msg, backend: str, typename: str):
    """Through the wire format too: CDR for rosbags, rclpy serialisation for rclpy."""
    if backend == "rosbags":
        ts = cv.msg_types("rosbags").typestore
        return ts.deserialize_cdr(ts.serialize_cdr(msg, typename), typename)
    from rclpy.serialization import deserialize_message, serialize_message

    return deserialize_message(serialize_message(msg), type(msg))


def _rigid(rng: np.random.Generator) -> np.ndarray:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    T = np.eye(4)
    T[:3, :3] = cv.quat_to_rot(*q)
    T[:3, 3] = rng.normal(size=3) * 3
    return T


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("enc,dtype,ch", ENCODINGS)
def test_image_roundtrip(backend: str, enc: str, dtype: type, ch: int) -> None:
    rng = np.random.default_rng(0)
    a = _array(dtype, ch, rng)
    hdr = cv.make_header(1_234_567_891_011, "cam", backend=backend)
    msg = _serialise_roundtrip(cv.numpy_to_image(a, enc, hdr, backend=backend), backend, "sensor_msgs/msg/Image")
    assert msg.encoding == enc and msg.height == 7 and msg.width == 11
    assert cv.stamp_to_ns(msg.header.stamp) == 1_234_567_891_011 and msg.header.frame_id == "cam"
    b = cv.image_to_numpy(msg)
    assert b.dtype == a.dtype and b.shape == a.shape
    np.testing.assert_array_equal(b, a)


@pytest.mark.parametrize("backend", BACKENDS)
def test_image_padded_step_and_big_endian(backend: str) -> None:
    """A row stride larger than the row and big-endian data are read correctly."""
    a = np.arange(12, dtype=np.uint16).reshape(3, 4)
    msg = cv.numpy_to_image(a, "mono16", backend=backend)
    rows = a.astype(">u2").view(np.uint8).reshape(3, 8)
    padded = np.zeros((3, 10), np.uint8)
    padded[:, :8] = rows
    msg.step, msg.is_bigendian = 10, 1
    msg.data = padded.reshape(-1) if backend == "rosbags" else padded.tobytes()
    np.testing.assert_array_equal(cv.image_to_numpy(msg), a)


@pytest.mark.parametrize("backend", BACKENDS)
def test_image_errors(backend: str) -> None:
    a = np.zeros((4, 5, 3), np.uint8)
    msg = cv.numpy_to_image(a, "rgb8", backend=backend)
    with pytest.raises(cv.ConversionError, match="expected one of"):
        cv.image_to_numpy(msg, expect="mono16")
    msg.step = 5  # smaller than 5 * 3
    with pytest.raises(cv.ConversionError, match="step"):
        cv.image_to_numpy(msg)
    msg = cv.numpy_to_image(a, "rgb8", backend=backend)
    msg.height = 5  # data too short for 5 rows
    with pytest.raises(cv.ConversionError, match="bytes"):
        cv.image_to_numpy(msg)
    msg = cv.numpy_to_image(a, "rgb8", backend=backend)
    msg.encoding = "yuv422_weird"
    with pytest.raises(cv.ConversionError, match="not supported"):
        cv.image_to_numpy(msg)
    with pytest.raises(cv.ConversionError, match="channels"):
        cv.numpy_to_image(np.zeros((4, 5), np.uint8), "rgb8", backend=backend)
    with pytest.raises(cv.ConversionError, match="do not fit"):
        cv.numpy_to_image(np.full((2, 2), 70000, np.int64), "mono16", backend=backend)
    with pytest.raises(cv.ConversionError, match="dtype"):
        cv.numpy_to_image(np.zeros((2, 2), np.float32), "mono8", backend=backend)


@pytest.mark.parametrize("backend", BACKENDS)
def test_camera_info_roundtrip_and_errors(backend: str) -> None:
    K = np.array([[525.0, 0, 319.5], [0, 526.0, 239.5], [0, 0, 1]])
    hdr = cv.make_header(5, "cam", backend=backend)
    msg = _serialise_roundtrip(cv.make_camera_info(K, 640, 480, hdr, backend=backend), backend,
                               "sensor_msgs/msg/CameraInfo")
    K2, w, h = cv.camera_info_to_intrinsics(msg)
    np.testing.assert_array_equal(K2, K)
    assert (w, h) == (640, 480) and cv.stamp_to_ns(msg.header.stamp) == 5
    bad = cv.make_camera_info(np.zeros((3, 3)), 640, 480, backend=backend)
    with pytest.raises(cv.ConversionError, match="pinhole"):
        cv.camera_info_to_intrinsics(bad)
    with pytest.raises(cv.ConversionError, match="empty"):
        cv.camera_info_to_intrinsics(cv.make_camera_info(K, 0, 480, backend=backend))


def test_intrinsics_problem_names_what_is_wrong() -> None:
    K = np.array([[525.0, 0, 319.5], [0, 526.0, 239.5], [0, 0, 1]])
    assert cv.intrinsics_problem(K) is None
    nan = K.copy()
    nan[0, 2] = np.nan
    flipped = K.copy()
    flipped[1, 1] = -1.0
    row = K.copy()
    row[2, 2] = 0.0
    for bad, needle in ((np.zeros((3, 3)), "fx, fy > 0"), (nan, "non-finite"), (flipped, "fy=-1"),
                        (row, "last row"), (np.eye(4), "3x3")):
        assert needle in cv.intrinsics_problem(bad)


@pytest.mark.parametrize("backend", BACKENDS)
def test_pose_roundtrip(backend: str) -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        T = _rigid(rng)
        hdr = cv.make_header(7, "map", backend=backend)
        ps = _serialise_roundtrip(cv.matrix_to_pose_stamped(T, hdr, backend=backend), backend,
                                  "geometry_msgs/msg/PoseStamped")
        np.testing.assert_allclose(cv.pose_to_matrix(ps), T, atol=1e-12)
        assert ps.header.frame_id == "map"
        od = _serialise_roundtrip(cv.matrix_to_odometry(T, hdr, child_frame_id="cam", backend=backend), backend,
                                  "nav_msgs/msg/Odometry")
        np.testing.assert_allclose(cv.pose_to_matrix(od), T, atol=1e-12)
        assert od.child_frame_id == "cam"
    # 180-degree rotations exercise the non-trace branches of the quaternion extraction
    for axis in np.eye(3):
        T = np.eye(4)
        T[:3, :3] = 2 * np.outer(axis, axis) - np.eye(3)
        np.testing.assert_allclose(cv.pose_to_matrix(cv.matrix_to_pose_stamped(T, backend=backend)), T, atol=1e-12)


@pytest.mark.parametrize("backend", BACKENDS)
def test_pose_errors(backend: str) -> None:
    T = np.eye(4)
    T[0, 3] = np.nan
    with pytest.raises(cv.ConversionError, match="non-finite"):
        cv.matrix_to_pose_stamped(T, backend=backend)
    S = np.eye(4)
    S[:3, :3] *= 1.5
    with pytest.raises(cv.ConversionError, match="orthonormal"):
        cv.matrix_to_pose_stamped(S, backend=backend)
    M = np.eye(4)
    M[0, 0] = -1  # reflection: det -1
    with pytest.raises(cv.ConversionError, match="orthonormal"):
        cv.matrix_to_pose_stamped(M, backend=backend)
    with pytest.raises(cv.ConversionError, match="shape"):
        cv.matrix_to_pose_stamped(np.eye(3), backend=backend)
    msg = cv.matrix_to_pose_stamped(np.eye(4), backend=backend)
    msg.pose.orientation.w = 2.0
    with pytest.raises(cv.ConversionError, match="unit quaternion"):
        cv.pose_to_matrix(msg)
    msg.pose.orientation.w = float("inf")
    with pytest.raises(cv.ConversionError, match="non-finite"):
        cv.pose_to_matrix(msg)


@pytest.mark.parametrize("backend", BACKENDS)
def test_pointcloud2_roundtrip(backend: str) -> None:
    rng = np.random.default_rng(2)
    n = 50
    fields = {"x": rng.normal(size=n).astype(np.float32), "y": rng.normal(size=n).astype(np.float32),
              "z": rng.normal(size=n).astype(np.float32), "label": rng.integers(0, 60, n).astype(np.uint16),
              "uncertainty": rng.random(n).astype(np.float64), "weight": rng.integers(-5, 5, n).astype(np.int8),
              "voxel": rng.integers(0, 2**31, n).astype(np.int32)}
    msg = _serialise_roundtrip(cv.arrays_to_pointcloud2(fields, backend=backend), backend,
                               "sensor_msgs/msg/PointCloud2")
    out = cv.pointcloud2_to_arrays(msg)
    assert list(out) == list(fields)
    for k, v in fields.items():
        assert out[k].dtype == v.dtype
        np.testing.assert_array_equal(out[k], v)
    with pytest.raises(cv.ConversionError, match="different lengths"):
        cv.arrays_to_pointcloud2({"x": np.zeros(3, np.float32), "y": np.zeros(4, np.float32)}, backend=backend)
    with pytest.raises(cv.ConversionError, match="unsupported dtype"):
        cv.arrays_to_pointcloud2({"x": np.zeros(3, np.complex64)}, backend=backend)
    msg.data = msg.data[:-3] if backend == "rosbags" else bytes(msg.data)[:-3]
    with pytest.raises(cv.ConversionError, match="bytes"):
        cv.pointcloud2_to_arrays(msg)


@pytest.mark.parametrize("backend", BACKENDS)
def test_pointcloud2_fields_are_aligned_to_their_size(backend: str) -> None:
    """Each field at a multiple of its size, point_step a multiple of 4 (and of the widest field), zero
    padding; the reader takes the padding out again (through the wire format)."""
    n = 5
    fields = {"a": np.arange(n, dtype=np.uint8), "x": np.linspace(0, 1, n, dtype=np.float32),
              "label": np.arange(n, dtype=np.uint16), "u": np.full(n, 0.5, np.float32),
              "d": np.arange(n, dtype=np.float64), "b": np.arange(n, dtype=np.int8)}
    assert cv.pointcloud2_layout({k: v.dtype for k, v in fields.items()}) == (
        {"a": 0, "x": 4, "label": 8, "u": 12, "d": 16, "b": 24}, 32)
    msg = _serialise_roundtrip(cv.arrays_to_pointcloud2(fields, backend=backend), backend,
                               "sensor_msgs/msg/PointCloud2")
    assert [(f.name, f.offset, f.count) for f in msg.fields] == [
        ("a", 0, 1), ("x", 4, 1), ("label", 8, 1), ("u", 12, 1), ("d", 16, 1), ("b", 24, 1)]
    assert msg.point_step == 32 and msg.row_step == 32 * n and len(bytes(msg.data)) == 32 * n
    raw = np.frombuffer(bytes(msg.data), np.uint8).reshape(n, 32)
    assert not raw[:, [1, 2, 3, 10, 11, 25, 26, 27, 28, 29, 30, 31]].any()  # padding is zero
    out = cv.pointcloud2_to_arrays(msg)
    for k, v in fields.items():
        assert out[k].dtype == v.dtype
        np.testing.assert_array_equal(out[k], v)
    # float32 fields only: no padding at all, point_step = 4 x fields
    msg = cv.arrays_to_pointcloud2({"x": fields["x"], "y": fields["u"], "z": fields["x"]}, backend=backend)
    assert [f.offset for f in msg.fields] == [0, 4, 8] and msg.point_step == 12


def test_pack_rgb_is_the_rviz_float_bit_pattern() -> None:
    colors = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [1, 2, 3], [255, 255, 255], [0, 0, 0]], np.uint8)
    rgb = cv.pack_rgb(colors)
    assert rgb.dtype == np.float32 and np.isfinite(rgb).all()
    np.testing.assert_array_equal(rgb.view(np.uint32), [0xFF0000, 0x00FF00, 0x0000FF, 0x010203, 0xFFFFFF, 0])
    np.testing.assert_array_equal(cv.unpack_rgb(rgb), colors)
    np.testing.assert_array_equal(cv.unpack_rgb(rgb.view(np.uint32)), colors)
    np.testing.assert_array_equal(cv.unpack_rgb(rgb.astype(">f4")), colors)  # big-endian input: the same bits
    np.testing.assert_array_equal(cv.pack_rgb(colors.astype(np.int64)), rgb)
    # in a cloud: bytes 12..15 of each point are B, G, R, 0 (little-endian uint32 0x00RRGGBB)
    msg = cv.arrays_to_pointcloud2({"x": np.zeros(6, np.float32), "y": np.zeros(6, np.float32),
                                    "z": np.zeros(6, np.float32), "rgb": rgb}, backend="rosbags")
    raw = np.frombuffer(bytes(msg.data), np.uint8).reshape(6, 16)
    np.testing.assert_array_equal(raw[:, 12:15], colors[:, ::-1])
    assert not raw[:, 15].any()
    with pytest.raises(cv.ConversionError, match="'rgb'.*shape"):
        cv.pack_rgb(np.zeros((4, 4), np.uint8))
    with pytest.raises(cv.ConversionError, match="'rgb'.*0..255"):
        cv.pack_rgb(np.full((2, 3), 256, np.int32))
    with pytest.raises(cv.ConversionError, match="'rgb'"):
        cv.unpack_rgb(np.zeros(3, np.float64))


@pytest.mark.parametrize("backend", BACKENDS)
def test_pointcloud2_rejects_inconsistent_input_naming_the_field(backend: str) -> None:
    x = np.zeros(4, np.float32)
    with pytest.raises(cv.ConversionError, match="'y' has 3 points, 'x' has 4"):
        cv.arrays_to_pointcloud2({"x": x, "y": np.zeros(3, np.float32)}, backend=backend)
    with pytest.raises(cv.ConversionError, match="'n' must be 1-D"):
        cv.arrays_to_pointcloud2({"x": x, "n": np.zeros((4, 3), np.float32)}, backend=backend)
    with pytest.raises(cv.ConversionError, match="'c' has unsupported dtype"):
        cv.arrays_to_pointcloud2({"x": x, "c": np.zeros(4, np.complex64)}, backend=backend)
    with pytest.raises(cv.ConversionError, match="name"):
        cv.arrays_to_pointcloud2({"": x}, backend=backend)

    def cloud(**kw):
        msg = cv.arrays_to_pointcloud2({"x": x, "y": x, "z": x}, backend=backend)
        t = cv.msg_types(backend)
        for name, off in kw.items():
            msg.fields.append(t.PointField(name=name, offset=off, datatype=7, count=1))
        return msg

    with pytest.raises(cv.ConversionError, match="'w' .*does not fit point_step 12"):
        cv.pointcloud2_to_arrays(cloud(w=10))
    with pytest.raises(cv.ConversionError, match="'w' .*overlaps field 'y'"):
        cv.pointcloud2_to_arrays(cloud(w=6))
    with pytest.raises(cv.ConversionError, match="'x' appears twice"):
        cv.pointcloud2_to_arrays(cloud(x=0))
    msg = cloud()
    msg.row_step = 8
    with pytest.raises(cv.ConversionError, match="row_step 8"):
        cv.pointcloud2_to_arrays(msg)


def test_pointcloud2_reader_takes_row_padding_and_unaligned_fields() -> None:
    """Other publishers' clouds: two rows with padding at their ends, an unaligned float32."""
    t = cv.msg_types("rosbags")
    w, h, step, row_step = 3, 2, 7, 24
    lab = np.arange(w * h, dtype=np.uint16)
    val = np.linspace(-1, 1, w * h).astype(np.float32)
    data = np.zeros((h, row_step), np.uint8)
    for i in range(w * h):
        r, c = divmod(i, w)
        data[r, c * step: c * step + 2] = np.frombuffer(lab[i:i + 1].tobytes(), np.uint8)
        data[r, c * step + 3: c * step + 7] = np.frombuffer(val[i:i + 1].tobytes(), np.uint8)
    msg = t.PointCloud2(header=cv.make_header(0, "map", "rosbags"), height=h, width=w, is_bigendian=False,
                        fields=[t.PointField(name="label", offset=0, datatype=4, count=1),
                                t.PointField(name="v", offset=3, datatype=7, count=1)],
                        point_step=step, row_step=row_step, data=data.reshape(-1), is_dense=True)
    out = cv.pointcloud2_to_arrays(msg)
    np.testing.assert_array_equal(out["label"], lab)
    np.testing.assert_array_equal(out["v"], val)


def test_backends_agree_on_the_wire() -> None:
    """A rosbags-built message deserialises in rclpy to the same content (bags played into ROS)."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Image

    a = np.random.default_rng(3).integers(0, 255, (5, 6, 3), dtype=np.uint8)
    ts = cv.msg_types("rosbags").typestore
    raw = ts.serialize_cdr(cv.numpy_to_image(a, "rgb8", cv.make_header(9, "c", backend="rosbags"),
                                             backend="rosbags"), "sensor_msgs/msg/Image")
    msg = deserialize_message(bytes(raw), Image)
    np.testing.assert_array_equal(cv.image_to_numpy(msg, expect="rgb8"), a)
    assert cv.stamp_to_ns(msg.header.stamp) == 9


def test_one_depth_rule_for_files_bags_and_topics():
    """0, 65535, negative and non-finite depth are 0.0 m ("no measurement") whatever the source."""
    from scim_ros.data import images

    mm = np.array([[0, 1500, 65535, 65534]], np.uint16)
    np.testing.assert_array_equal(images.depth_to_metres(mm), np.float32([[0, 1.5, 0, 65.534]]))
    np.testing.assert_array_equal(images.depth_to_metres(mm.astype(np.int32), shift=500.0), np.float32([[0, 3, 0, 131.068]]))
    m = np.array([[np.nan, -1.0, np.inf, 2.25]], np.float32)
    np.testing.assert_array_equal(images.depth_to_metres(m), np.float32([[0, 0, 0, 2.25]]))
    np.testing.assert_array_equal(images.depth_to_mm(np.float32([[np.nan, -1, 1.5, 70.0]])), [[0, 0, 1500, 0]])
    for enc, arr in (("16UC1", mm), ("mono16", mm), ("32FC1", m)):
        msg = cv.numpy_to_image(arr, enc, backend="rosbags")
        np.testing.assert_array_equal(cv.image_to_depth(msg), images.depth_to_metres(arr))
    with pytest.raises(cv.ConversionError, match="encoding"):
        cv.image_to_depth(cv.numpy_to_image(np.zeros((2, 2), np.uint8), "mono8", backend="rosbags"))


@pytest.mark.parametrize("enc", ["rgb8", "bgr8", "rgba8", "bgra8"])
def test_colour_encodings_decode_to_rgb(enc):
    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    img = rgb[..., ::-1] if enc.startswith("bgr") else rgb
    if enc.endswith("a8"):
        img = np.concatenate([img, np.full((2, 3, 1), 255, np.uint8)], axis=2)
    out = cv.image_to_rgb(cv.numpy_to_image(np.ascontiguousarray(img), enc, backend="rosbags"))
    np.testing.assert_array_equal(out, rgb)
    assert out.flags.c_contiguous and out.shape == (2, 3, 3)
