"""Scene readers/writers: export folders, .sens round trip and failure modes, real data samples."""

from __future__ import annotations

import shutil
import struct

import numpy as np
import pytest
from PIL import Image
from shared_data import shared_path

from scim_ros.data.scene import (
    LABEL_MAP_NAME,
    Frame,
    Scene,
    SceneError,
    TruncatedSensError,
    read_label_map,
    write_export,
    write_sens,
)
from scim_ros.data.stamps import EPOCH_NS, absolute_stamp
from scim_ros.synth.cache import cached_scene


@pytest.fixture(scope="module")
def synth_scene():
    return cached_scene(0, novel=("television",), n_frames=12, width=160, height=120)[0]


def _frames(n: int = 4, w: int = 64, h: int = 48, seed: int = 0) -> list[Frame]:
    rng = np.random.default_rng(seed)
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    out = []
    for i in range(n):
        pose = np.eye(4)
        pose[:3, 3] = [0.1 * i, 0.2, 1.0]
        depth = rng.uniform(0.5, 4.0, (h, w)).astype(np.float32)
        depth[0, :5] = 0
        color = (rng.random((h, w, 3)) * 255).astype(np.uint8)
        out.append(Frame(index=i, stamp_ns=1_000_000_000 + i * 40_000_000, color=color, depth=depth, pose=pose, K=K,
                         labels=rng.integers(0, 41, (h, w)).astype(np.uint16),
                         instances=rng.integers(0, 9, (h, w)).astype(np.uint16)))
    return out


def test_export_round_trip_of_synthetic_scene(synth_scene, tmp_path):
    sc = Scene.open(synth_scene)
    assert (sc.width, sc.height, len(sc), sc.skipped_invalid_pose) == (160, 120, 12, 0)
    frames = list(sc.frames())
    # rewrite through write_export and read again: labels/instances exact, depth within 1 mm, poses exact-ish
    out = write_export(tmp_path / "copy", frames, sc.K, identity_label_map=True)
    back = list(Scene.open(out).frames())
    assert [f.index for f in back] == list(range(12))
    for a, b in zip(frames, back):
        np.testing.assert_array_equal(a.labels, b.labels)
        np.testing.assert_array_equal(a.instances, b.instances)
        assert np.max(np.abs(a.depth - b.depth)) <= 0.0005 + 1e-6
        np.testing.assert_array_equal(a.depth == 0, b.depth == 0)
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-8)
        assert a.stamp_ns == b.stamp_ns == EPOCH_NS + round(a.index * 1e9 / 30)   # never time 0
        assert np.mean(np.abs(a.color.astype(int) - b.color.astype(int))) < 6  # jpeg twice
    assert not any(p.name.endswith(".tmp") for p in tmp_path.iterdir())


def test_label_map_keeps_last_duplicate_and_missing_tsv_is_an_error(synth_scene, tmp_path):
    tsv = tmp_path / "labels.tsv"
    tsv.write_text("id\traw_category\tcategory\tcount\tnyu40id\n1\twall\twall\t1\t1\n107\ta\ta\t1\t3\n"
                   "5\tx\tx\t1\t7\n107\tb\tb\t1\t39\n")
    lut = read_label_map(tsv)
    assert lut[107] == 39 and lut[5] == 7 and lut[1] == 1 and lut[2] == 0
    scene = tmp_path / "scene"
    shutil.copytree(synth_scene, scene)
    (scene / LABEL_MAP_NAME).unlink()
    with pytest.raises(SceneError, match=LABEL_MAP_NAME):
        Scene.open(scene)
    # explicit label map: raw ids remapped through it (ids not in the table become 0)
    sc = Scene.open(scene, label_map=tsv)
    f = next(sc.frames())
    raw = np.asarray(Image.open(scene / "label-filt" / "0.png"))
    np.testing.assert_array_equal(f.labels, np.where(raw == 1, 1, np.where(raw == 5, 7, 0)))
    # the commands take it too (ScanNet keeps the tsv at the dataset root, not beside each scene)
    from scim_ros.cli import convert
    from scim_ros.evaluation.sources import iter_gt

    assert convert.main([str(scene), "-o", str(tmp_path / "nomap"), "--max-frames", "2"]) == 1
    assert not (tmp_path / "nomap").exists()
    assert convert.main([str(scene), "-o", str(tmp_path / "bag"), "--max-frames", "2", "--label-map", str(tsv)]) == 0
    gt = [g.labels for g in iter_gt(tmp_path / "bag")]
    np.testing.assert_array_equal(gt[0], f.labels)
    assert [g.labels.tolist() for g in iter_gt(scene, max_frames=1, label_map=tsv)] == [f.labels.tolist()]
    with pytest.raises(SceneError, match="does not exist"):   # a given map that is not there is never ignored
        Scene.open(scene, label_map=tmp_path / "typo.tsv")
    # found in the parent folder too
    shutil.copy(tsv, tmp_path / LABEL_MAP_NAME)
    assert Scene.open(scene).label_map_path == tmp_path / LABEL_MAP_NAME


def test_official_label_map_duplicates():
    p = shared_path("scannet-meta/scannetv2-labels.combined.tsv")
    lut = read_label_map(p)
    rows = {}
    for line in p.read_text().splitlines()[1:]:
        c = line.split("\t")
        rows[int(c[0])] = int(c[4])  # last row wins
    for raw in (107, 188, 385):
        assert lut[raw] == rows[raw]


def test_real_scannet_export_sample():
    p = shared_path("scannet-export-sample/scene0707_00")
    sc = Scene.open(p)
    assert (sc.width, sc.height, len(sc)) == (640, 480, 3)
    # colour intrinsics (1296x968) scaled to 640x480 agree with the depth intrinsics to ~1 px
    np.testing.assert_allclose(sc.K[0, 0], 575.67, atol=1.5)
    np.testing.assert_allclose(sc.K[:2, 2], [320.3, 240.1], atol=1.5)
    fr = list(sc.frames())
    assert [f.index for f in fr] == [0, 1, 2]
    for f in fr:
        assert f.color.shape == (480, 640, 3) and f.color.dtype == np.uint8
        assert f.depth.dtype == np.float32 and 0.5 < f.depth.max() < 10
        assert 0.5 < np.mean(f.depth > 0) < 1
        assert f.labels is None and f.instances is None
        np.testing.assert_allclose(f.pose[3], [0, 0, 0, 1])
    np.testing.assert_allclose(fr[0].pose[0, 3], 4.081630)


def test_real_7scenes():
    p = shared_path("7scenes-redkitchen-300")
    sc = Scene.open(p)
    assert sc.kind == "7scenes" and len(sc) == 300 and (sc.width, sc.height) == (640, 480)
    np.testing.assert_allclose(sc.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    it = sc.frames()
    f0, f1 = next(it), next(it)
    raw = np.asarray(Image.open(p / "frame-000000.depth.png"))
    np.testing.assert_array_equal(f0.depth == 0, (raw == 0) | (raw == 65535))
    np.testing.assert_allclose(f0.depth[raw == 1000], 1.0)
    assert f1.stamp_ns - f0.stamp_ns == round(1e9 / 30)
    np.testing.assert_allclose(f0.pose, np.loadtxt(p / "frame-000000.pose.txt"))


def test_sens_round_trip(tmp_path):
    frames = _frames()
    K = frames[0].K
    p = write_sens(tmp_path / "s.sens", frames, K)
    # header layout as in ScanNet's SensorData.py
    raw = p.read_bytes()
    assert struct.unpack("<I", raw[:4])[0] == 4
    sc = Scene.open(p)
    assert sc.kind == "sens" and len(sc) == 4 and (sc.width, sc.height) == (64, 48)
    np.testing.assert_allclose(sc.K, K, atol=1e-4)
    back = list(sc.frames())
    for a, b in zip(frames, back):
        assert a.index == b.index and b.stamp_ns == absolute_stamp(a.stamp_ns)  # microsecond stamps survive
        assert np.max(np.abs(a.depth - b.depth)) <= 0.0005 + 1e-6
        np.testing.assert_array_equal(b.depth[0, :5], 0)
        np.testing.assert_allclose(a.pose, b.pose, atol=1e-6)
        assert b.labels is None


def test_truncated_sens_names_file_and_frame(tmp_path):
    p = write_sens(tmp_path / "s.sens", _frames(5), _frames(1)[0].K)
    data = p.read_bytes()
    cut = tmp_path / "cut.sens"
    cut.write_bytes(data[: int(len(data) * 0.7)])
    with pytest.raises(TruncatedSensError) as e:
        Scene.open(cut)
    assert str(cut) in str(e.value) and f"frame {e.value.frame} of 5" in str(e.value)
    assert 1 <= e.value.frame <= 4
    sc = Scene.open(cut, allow_truncated=True)
    assert sc.truncated_at == e.value.frame and len(sc) == e.value.frame
    assert len(list(sc.frames())) == e.value.frame
    with pytest.raises(SceneError, match="header"):
        (tmp_path / "tiny.sens").write_bytes(data[:30])
        Scene.open(tmp_path / "tiny.sens")


def _small_export(tmp_path):
    frames = _frames(3)
    return write_export(tmp_path / "exp", frames, frames[0].K, identity_label_map=True)


def test_missing_pose_file_names_it(tmp_path):
    p = _small_export(tmp_path)
    (p / "pose" / "1.txt").unlink()
    with pytest.raises(SceneError, match=r"pose/1\.txt"):
        Scene.open(p)


def test_8bit_depth_png_is_an_error(tmp_path):
    p = _small_export(tmp_path)
    Image.fromarray(np.full((48, 64), 7, np.uint8)).save(p / "depth" / "2.png")
    sc = Scene.open(p)
    with pytest.raises(SceneError, match=r"depth/2\.png.*16-bit"):
        list(sc.frames())


def test_nan_pose_is_skipped_and_counted(tmp_path):
    p = _small_export(tmp_path)
    bad = np.full((4, 4), -np.inf)
    np.savetxt(p / "pose" / "1.txt", bad)
    sc = Scene.open(p)
    assert sc.skipped_invalid_pose == 1 and len(sc) == 2
    assert [f.index for f in sc.frames()] == [0, 2]
    # same in .sens
    frames = _frames(3)
    frames[2].pose = np.full((4, 4), np.nan)
    s = Scene.open(write_sens(tmp_path / "n.sens", frames, frames[0].K))
    assert s.skipped_invalid_pose == 1 and [f.index for f in s.frames()] == [0, 1]


def test_colour_without_depth_is_counted(tmp_path):
    p = _small_export(tmp_path)
    (p / "depth" / "1.png").unlink()
    sc = Scene.open(p)
    assert sc.missing_depth == (1,) and sc.skipped_missing_depth == 1
    assert [f.index for f in sc.frames()] == [0, 2]
    assert Scene.open(_small_export(tmp_path / "b")).skipped_missing_depth == 0


def test_invalid_depth_values_become_zero(tmp_path):
    p = _small_export(tmp_path)
    d = np.asarray(Image.open(p / "depth" / "0.png")).copy()
    d[1, :3] = 65535
    Image.fromarray(d).save(p / "depth" / "0.png")
    f = next(Scene.open(p).frames())
    assert np.all(f.depth[1, :3] == 0) and np.all(np.isfinite(f.depth))


def test_colour_resized_to_depth_and_intrinsics_scaled(tmp_path):
    frames = _frames(2)
    for f in frames:
        f.color = np.asarray(Image.fromarray(f.color).resize((128, 96)))
    Kc = np.array([[100.0, 0, 63.5], [0, 100.0, 47.5], [0, 0, 1]])
    p = write_export(tmp_path / "hi", frames, Kc, K_depth=frames[0].K, identity_label_map=True)
    sc = Scene.open(p)
    np.testing.assert_allclose(sc.K, [[50, 0, 31.5], [0, 50, 23.5], [0, 0, 1]])
    assert next(sc.frames()).color.shape == (48, 64, 3)


def test_unknown_layout_is_an_error(tmp_path):
    with pytest.raises(SceneError, match="unknown scene layout"):
        Scene.open(tmp_path)
    with pytest.raises(SceneError, match="no such"):
        Scene.open(tmp_path / "nope")
