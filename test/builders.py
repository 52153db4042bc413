"""Builders of small synthetic inputs shared by tests of several subpackages (the fixtures in conftest.py
hand them to tests; module-level helpers import them from here)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from scim_ros.discovery import samples as sm


def fake_records(n: int = 16, novel: bool = True, H: int = 48, W: int = 48, F: int = 16, seed: int = 0,
                 split: bool = True, colour_noise: bool = True):
    """Wall | floor | object; the map labels the object half floor, half cabinet and is unsure of it
    (``split=False``: all cabinet, which the paper's merge rule folds into cabinet)."""
    rng = np.random.default_rng(seed)
    centres = rng.normal(size=(3, F))
    region = np.zeros((H, W), int)
    region[:, W // 3:2 * W // 3] = 1
    region[:, 2 * W // 3:] = 2
    recs = []
    for i in range(n):
        labels = np.array([1, 2, 3])[region].astype(np.uint16)
        unc = (0.1 + 0.1 * rng.random((H, W))).astype(np.float32)
        if novel:
            if split:
                labels[(region == 2) & (np.arange(H)[:, None] % 16 < 8)] = 2
            unc[region == 2] += 2.0
        vox = (np.arange(H * W).reshape(H, W) + i * H * W).astype(np.int64)
        rendering = SimpleNamespace(depth=np.full((H, W), 2.0, np.float32), labels=labels, uncertainty=unc,
                                    voxel_ids=vox)
        reg8 = region[4::8, 4::8]
        feats = (centres[reg8] + 0.3 * rng.normal(size=reg8.shape + (F,))).transpose(2, 0, 1).astype(np.float32)
        col = np.array([[200, 50, 50], [50, 200, 50], [50, 50, 200]], np.uint8)[region]
        if colour_noise:
            col = np.clip(col.astype(int) + rng.integers(-10, 10, col.shape), 0, 255).astype(np.uint8)
        recs.append(sm.FrameRecord(index=i, stamp_ns=i * 10**8, color=col, pose=np.eye(4),
                                   K=np.array([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]]),
                                   rendering=rendering, pred_labels=labels.copy(), features=feats))
    return recs


def make_record(index: int, H: int = 48, W: int = 64, F: int = 4, hole: bool = True, features: bool = True,
                depth: float = 2.0) -> sm.FrameRecord:
    rng = np.random.default_rng(index)
    vox = (np.arange(H * W).reshape(H, W) + 1000 * index).astype(np.int32)
    labels = np.ones((H, W), np.uint16)
    labels[:, W // 2:] = 2
    unc = np.full((H, W), 0.1, np.float32)
    d = np.full((H, W), depth, np.float32)
    if hole:  # left 16 columns: no map hit
        vox[:, :16] = -1
        labels[:, :16] = 0
        unc[:, :16] = np.nan
        d[:, :16] = 0
    rendering = SimpleNamespace(depth=d, labels=labels, uncertainty=unc, voxel_ids=vox)
    K = np.array([[50.0, 0, W / 2], [0, 50.0, H / 2], [0, 0, 1]])
    pose = np.eye(4)
    pose[:3, 3] = [1.0, 2.0, 3.0]
    return sm.FrameRecord(index=index, stamp_ns=index * 1000, color=rng.integers(0, 255, (H, W, 3), dtype=np.uint8),
                          pose=pose, K=K, rendering=rendering, pred_labels=labels.copy(),
                          entropy=np.full((H // 8, W // 8), 0.25, np.float32),
                          features=rng.normal(size=(F, H // 8, W // 8)).astype(np.float32) if features else None)


TINY_MODEL = dict(arch="deeplabv3plus", backbone="resnet18", num_classes=40, output_stride=16, aspp_channels=16,
                  decoder_channels=16, base_width=8)


def tiny_checkpoint(path, seed: int = 0):
    """A randomly initialised, very small segmentation checkpoint (no calibrated delta)."""
    import torch

    from scim_ros.perception import segmentation as seg

    torch.manual_seed(seed)
    model = seg.build_model(**TINY_MODEL).eval()
    return seg.save_checkpoint(path, model, seg.model_meta(model))


def camera_bag(path, frames):
    """A bag with the topic contract's camera topics from ``frames``: dicts with ``stamp_ns``, ``color``
    (H x W x 3 uint8), ``depth`` (H x W float32 m), ``K`` and ``pose`` (4x4) or ``pose_raw`` (x, y, z, qx, qy,
    qz, qw, written as given: NaN or non-unit quaternions too); optional ``depth_encoding`` (16UC1 mm, the
    default, or 32FC1 m, NaN kept) and ``bag_ns`` (receive time, default the stamp)."""
    from scim_ros.data import bag as bagio
    from scim_ros.data import conversions as cv
    from scim_ros.data.images import depth_to_mm

    t = cv.msg_types("rosbags")
    w = bagio.BagWriter(path).open()
    for topic, typ in (("/camera/color/image_raw", "sensor_msgs/msg/Image"),
                       ("/camera/color/camera_info", "sensor_msgs/msg/CameraInfo"),
                       ("/camera/depth/image_raw", "sensor_msgs/msg/Image"),
                       ("/camera/pose", "geometry_msgs/msg/PoseStamped")):
        w.add_topic(topic, typ)
    for f in frames:
        s, at = int(f["stamp_ns"]), int(f.get("bag_ns", f["stamp_ns"]))
        hdr = cv.make_header(s, "camera_color_optical_frame", backend="rosbags")
        color, depth = f["color"], np.asarray(f["depth"], np.float32)
        w.write("/camera/color/image_raw", at, cv.numpy_to_image(color, "rgb8", hdr, backend="rosbags"))
        w.write("/camera/color/camera_info", at,
                cv.make_camera_info(f["K"], color.shape[1], color.shape[0], hdr, backend="rosbags"))
        if f.get("depth_encoding", "16UC1") == "32FC1":
            dmsg = cv.numpy_to_image(depth, "32FC1", hdr, backend="rosbags")
        else:
            dmsg = cv.numpy_to_image(depth_to_mm(np.nan_to_num(depth)), "16UC1", hdr, backend="rosbags")
        w.write("/camera/depth/image_raw", at, dmsg)
        phdr = cv.make_header(s, "map", backend="rosbags")
        if "pose_raw" in f:
            x, y, z, qx, qy, qz, qw = (float(v) for v in f["pose_raw"])
            pose = t.PoseStamped(header=phdr, pose=t.Pose(position=t.Point(x=x, y=y, z=z),
                                                          orientation=t.Quaternion(x=qx, y=qy, z=qz, w=qw)))
        else:
            pose = cv.matrix_to_pose_stamped(f["pose"], phdr, backend="rosbags")
        w.write("/camera/pose", at, pose)
    return w.close()


def scene_frames(n: int = 8):
    """The first ``n`` frames of a small cached synthetic scene (160 x 120, a television) as camera_bag dicts."""
    from scim_ros.data.scene import Scene
    from scim_ros.synth.cache import cached_scene

    path = cached_scene(seed=1, novel=("television",), n_frames=30, width=160, height=120, trajectories=1)[0]
    out = []
    for i, fr in enumerate(Scene.open(path).frames()):
        if i >= n:
            break
        out.append({"stamp_ns": 10**9 + i * 33_333_333, "color": fr.color, "depth": fr.depth, "K": fr.K,
                    "pose": fr.pose})
    return out


class RandomScene:
    """A scene of random 64 x 48 colour and depth frames at 30 Hz from ``start_ns`` (``convert_scene`` takes it):
    the player and recorder tests need bags, not content. ``step_x`` moves the camera along x per frame."""

    skipped_invalid_pose = 0

    def __init__(self, name: str, n: int, seed: int, start_ns: int, step_x: float = 0.0) -> None:
        self.name, self.n, self.seed, self.start_ns, self.step_x = name, n, seed, start_ns, step_x

    def frames(self):
        from scim_ros.data.scene import Frame

        rng = np.random.default_rng(self.seed)
        for i in range(self.n):
            T = np.eye(4)
            T[0, 3] = self.step_x * i
            yield Frame(index=i, stamp_ns=self.start_ns + i * 33_333_333,
                        color=rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
                        depth=rng.uniform(0.5, 3, (48, 64)).astype(np.float32), pose=T,
                        K=np.array([[40.0, 0, 32], [0, 40.0, 24], [0, 0, 1]]))
