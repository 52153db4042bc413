"""Semantic TSDF map: fusion quality, global ids, memory bounds, persistence, bad input."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import torch
from box_room import (
    K_SMALL,
    LABEL_BOX,
    LABEL_FLOOR,
    ROOM,
    BoxScene,
    H,
    W,
    box_map,
    orbit_poses,
    same_render,
)
from shared_data import shared_path

from scim_ros.data import conversions as cv
from scim_ros.data.classes import palette
from scim_ros.errors import MapFullError, MapInputError, NoValidDepthError
from scim_ros.mapping.semantic_map import SemanticMap
from scim_ros.mapping.surface import Surface
from scim_ros.mapping.tensors import gather, o3d_device, scatter_
from scim_ros.mapping.voxels import MAX_VOXEL_ID

# ----------------------------------------------------------------------------------------------
# fusion quality
# ----------------------------------------------------------------------------------------------

def test_render_matches_geometry_and_labels(boxmap):
    m, scene, poses = boxmap
    errs, lab_acc, unc_err = [], [], []
    for T in poses[::3]:
        d, lab = scene.frame(T, K_SMALL, W, H)
        r = m.render(K_SMALL, T, W, H)
        ok = r.valid & (d > 0)
        assert ok.mean() > 0.9
        errs.append(np.abs(r.depth[ok] - d[ok]))
        lab_acc.append((r.labels[ok] == lab[ok]).mean())
        unc_err.append(np.abs(r.uncertainty[ok] - lab[ok] / 10.0))
    err = np.concatenate(errs)
    # exact depth: the ray caster samples the nearest voxel while marching, so about a quarter voxel
    assert np.median(err) < 0.4 * m.voxel_size, np.median(err)
    assert np.mean(lab_acc) > 0.93
    # uncertainty is the voxel mean of the pixel values (here = label / 10): exact away from edges
    ue = np.concatenate(unc_err)
    assert np.isnan(ue).mean() < 0.02  # nearly every hit voxel got votes
    assert np.nanmedian(ue) < 1e-5


def _miou(gts, preds, n=41) -> float:
    conf = np.zeros((n, n), np.int64)
    for g, p in zip(gts, preds):
        sel = g > 0
        conf += np.bincount(g[sel].astype(np.int64) * n + p[sel], minlength=n * n).reshape(n, n)
    present = conf.sum(1) > 0
    tp = np.diag(conf)
    iou = tp / np.maximum(conf.sum(1) + conf.sum(0) - tp, 1)
    return float(iou[present].mean())


def _corrupt(lab: np.ndarray, rng: np.random.Generator, flip: float = 0.3, blobs: int = 3) -> np.ndarray:
    """Independent per-frame noise: random label flips + a few wrong-class discs."""
    out = lab.copy()
    h, w = lab.shape
    f = rng.random(lab.shape) < flip
    out[f] = rng.integers(1, 41, int(f.sum()))
    yy, xx = np.mgrid[:h, :w]
    for _ in range(blobs):
        cy, cx, rad = rng.integers(0, h), rng.integers(0, w), rng.integers(h // 12, h // 5)
        out[(yy - cy) ** 2 + (xx - cx) ** 2 < rad**2] = rng.integers(1, 41)
    out[lab == 0] = 0
    return out


def test_map_voting_beats_single_frames_on_synthetic_scene():
    from scim_ros.data.scene import Scene
    from scim_ros.synth.cache import cached_scene

    path = cached_scene(0, n_frames=30, width=160, height=120)[0]
    sc = Scene.open(path)
    frames = list(sc.frames())
    rng = np.random.default_rng(0)
    m = SemanticMap(voxel_size=0.04)
    noisy = []
    for fr in frames:
        p = _corrupt(fr.labels, rng)
        noisy.append(p)
        m.integrate(fr.depth, fr.K, fr.pose, p, rng.random(p.shape).astype(np.float32), fr.color)
    rendered, errs = [], []
    for fr in frames:
        r = m.render(fr.K, fr.pose, fr.depth.shape[1], fr.depth.shape[0])
        rendered.append(r.labels)
        ok = r.valid & (fr.depth > 0)
        errs.append(np.abs(r.depth[ok] - fr.depth[ok]))
    gts = [fr.labels for fr in frames]
    miou_frames, miou_map = _miou(gts, noisy), _miou(gts, rendered)
    assert miou_map >= miou_frames + 0.1, (miou_frames, miou_map)
    assert np.median(np.concatenate(errs)) < m.voxel_size


# ----------------------------------------------------------------------------------------------
# global voxel ids
# ----------------------------------------------------------------------------------------------

def test_voxel_ids_are_global_and_consistent(boxmap):
    m, scene, poses = boxmap
    s = m.surface()
    assert len(s) > 1000
    assert np.all(np.diff(s.voxel_ids) > 0)  # sorted, unique
    assert len(np.unique(s.voxel_coords, axis=0)) == len(s)  # one voxel per id, over all blocks
    assert np.array_equal(m.voxel_coords_of(s.voxel_ids), s.voxel_coords)
    # the same local index appears in many blocks, with different ids
    res3 = m.block_resolution**3
    local = s.voxel_ids % res3
    vals, cnt = np.unique(local, return_counts=True)
    rep = vals[cnt > 1][0]
    assert len(np.unique(s.voxel_ids[local == rep])) == int(cnt[cnt > 1][0])
    assert s.voxel_ids.max() <= MAX_VOXEL_ID
    # rendered ids live in the same space: the voxel of a pixel contains its hit point
    id_to_coord: dict[int, tuple] = {}
    for T in poses[::4]:
        r = m.render(K_SMALL, T, W, H)
        v = r.valid
        ids = r.voxel_ids[v]
        assert (s.index_of(ids) >= 0).mean() > 0.97
        uu, vv = np.nonzero(v)[1], np.nonzero(v)[0]
        z = r.depth[v]
        pc = np.stack([(uu - K_SMALL[0, 2]) / K_SMALL[0, 0] * z, (vv - K_SMALL[1, 2]) / K_SMALL[1, 1] * z, z], 1)
        pw = pc @ T[:3, :3].T + T[:3, 3]
        cell = np.floor(pw / m.voxel_size).astype(np.int64)
        co = m.voxel_coords_of(ids)
        assert (np.abs(co - cell).max(1) == 0).mean() > 0.97
        assert (np.abs(co - cell).max(1) <= 1).all()
        for i, c in zip(ids[::7].tolist(), map(tuple, co[::7])):
            assert id_to_coord.setdefault(i, c) == c


def test_surface_fields(boxmap):
    m = boxmap[0]
    s = m.surface()
    n = len(s)
    assert s.points.shape == (n, 3) and s.points.dtype == np.float32
    assert s.normals.shape == (n, 3) and s.colors.shape == (n, 3) and s.colors.dtype == np.uint8
    # points lie on the room / box: inside the room bounds (+ a voxel)
    assert (s.points.min(0) > -m.voxel_size).all() and (s.points.max(0) < np.array(ROOM) + m.voxel_size).all()
    floor = s.labels == LABEL_FLOOR
    assert floor.sum() > 100
    assert np.median(np.abs(s.points[floor, 2])) < 0.2 * m.voxel_size
    assert np.median(s.normals[floor, 2]) > 0.95  # floor normals point up (into free space)
    f = s.pointcloud_fields()
    assert list(f) == ["x", "y", "z", "rgb", "label", "uncertainty", "weight"] and all(len(a) == n for a in f.values())
    np.testing.assert_array_equal(cv.unpack_rgb(f["rgb"]), palette()[s.labels])  # no colour integrated: by class
    assert s.index_of(np.array([-1, s.voxel_ids[5]])).tolist() == [-1, 5]


def _surface(labels: np.ndarray, colors: np.ndarray) -> Surface:
    n = len(labels)
    pts = np.arange(3 * n, dtype=np.float32).reshape(n, 3)
    return Surface(points=pts, normals=np.zeros((n, 3), np.float32), voxel_ids=np.arange(n, dtype=np.int64),
                   voxel_coords=np.zeros((n, 3), np.int64), labels=labels.astype(np.uint16),
                   votes=np.ones(n, np.int32), uncertainty=np.linspace(0, 1, n).astype(np.float32),
                   weight=np.full(n, 3.0, np.float32), colors=colors.astype(np.uint8))


def test_surface_pointcloud_fields_layout_and_colours():
    """The /scim/map/voxels layout: x y z rgb label uncertainty weight at 0 4 8 12 16 20 24, point_step 28;
    rgb is the map's colour with map_colors, else the class palette (novel ids past 255 too, 0 black)."""
    labels = np.array([0, 1, 5, 40, 41, 300])
    colors = np.array([[10, 20, 30], [200, 100, 0], [1, 2, 3], [255, 255, 255], [0, 0, 0], [9, 8, 7]])
    s = _surface(labels, colors)
    f = s.pointcloud_fields()
    assert {k: v.dtype for k, v in f.items()} == {
        "x": np.float32, "y": np.float32, "z": np.float32, "rgb": np.float32, "label": np.uint32,
        "uncertainty": np.float32, "weight": np.float32}
    offsets, step = cv.pointcloud2_layout({k: v.dtype for k, v in f.items()})
    assert offsets == {"x": 0, "y": 4, "z": 8, "rgb": 12, "label": 16, "uncertainty": 20, "weight": 24}
    assert step == 28
    pal = palette(301)
    np.testing.assert_array_equal(cv.unpack_rgb(f["rgb"]), pal[labels])
    assert cv.unpack_rgb(f["rgb"])[0].tolist() == [0, 0, 0]
    np.testing.assert_array_equal(f["label"], labels)
    np.testing.assert_array_equal(np.stack([f["x"], f["y"], f["z"]], 1), s.points)
    np.testing.assert_array_equal(cv.unpack_rgb(s.pointcloud_fields(map_colors=True)["rgb"]), colors)
    # through the message: the reader gives the same fields back
    out = cv.pointcloud2_to_arrays(cv.arrays_to_pointcloud2(f, backend="rosbags"))
    for k, v in f.items():
        np.testing.assert_array_equal(out[k], v)
    empty = _surface(np.zeros(0, int), np.zeros((0, 3), int)).pointcloud_fields()
    assert cv.arrays_to_pointcloud2(empty, backend="rosbags").point_step == 28


def test_surface_snapshot_is_a_copy_the_map_can_move_on_from():
    """The mapping node holds the map lock only for ``surface_snapshot``: the snapshot must not see
    frames integrated after it, and must give what ``surface`` gave at that moment."""
    scene, poses = BoxScene(), orbit_poses()
    m = SemanticMap(voxel_size=0.05)
    for i, T in enumerate(poses):
        if i == len(poses) // 2:
            before, snap = m.surface(), m.surface_snapshot()
        d, lab = scene.frame(T, K_SMALL, W, H)  # later views: new blocks, more votes, moved crossings
        m.integrate(d, K_SMALL, T, lab, lab.astype(np.float32) / 10.0)
    got, after = snap.surface(), m.surface()
    for f in ("voxel_ids", "points", "normals", "labels", "votes", "uncertainty", "weight", "colors"):
        assert np.array_equal(getattr(got, f), getattr(before, f), equal_nan=f == "uncertainty"), f
    assert len(after) > len(before)
    assert not np.array_equal(after.votes[after.index_of(before.voxel_ids)], before.votes)


# ----------------------------------------------------------------------------------------------
# persistence and export
# ----------------------------------------------------------------------------------------------

def test_save_load_round_trip(boxmap, tmp_path):
    m, _, poses = boxmap
    p = m.save(tmp_path / "map.npz")
    assert p.exists() and not list(tmp_path.glob(".*tmp*"))
    m2 = SemanticMap.load(p)
    assert m2.config() == m.config() and m2.frames_integrated == m.frames_integrated
    for T in poses[::4]:
        assert same_render(m.render(K_SMALL, T, W, H), m2.render(K_SMALL, T, W, H))
    s1, s2 = m.surface(), m2.surface()
    assert np.array_equal(s1.voxel_ids, s2.voxel_ids) and np.array_equal(s1.points, s2.points)
    assert np.array_equal(s1.labels, s2.labels)
    # the loaded map keeps integrating with fresh ids
    d, lab = BoxScene().frame(poses[0], K_SMALL, W, H)
    m2.integrate(d, K_SMALL, poses[0], lab)
    assert m2.frames_integrated == m.frames_integrated + 1


def test_export_ply(boxmap, tmp_path):
    m = boxmap[0]
    path = m.export_ply(tmp_path / "map.ply")
    pc = o3d.t.io.read_point_cloud(str(path))
    assert pc.point.positions.shape[0] == len(m.surface())
    assert "colors" in pc.point


def test_load_rejects_other_files(tmp_path):
    np.savez(tmp_path / "x.npz", a=np.zeros(3))
    with pytest.raises(MapInputError):
        SemanticMap.load(tmp_path / "x.npz")


# ----------------------------------------------------------------------------------------------
# bad input never corrupts the map
# ----------------------------------------------------------------------------------------------

def test_bad_input_is_rejected_without_touching_the_map():
    m, scene, poses = box_map()
    T = poses[1]
    d, lab = scene.frame(T, K_SMALL, W, H)
    before = m.render(K_SMALL, T, W, H)
    n0 = m.frames_integrated
    nan_pose = T.copy()
    nan_pose[0, 3] = np.nan
    skew = T.copy()
    skew[:3, :3] *= 1.1
    col = np.zeros((H, W, 3), np.uint8)
    bad = {
        "colour size": dict(depth=d, K=K_SMALL, pose=T, labels=lab, color=np.zeros((H // 2, W // 2, 3), np.uint8)),
        "labels size": dict(depth=d, K=K_SMALL, pose=T, labels=lab[:-1]),
        "uncertainty size": dict(depth=d, K=K_SMALL, pose=T, uncertainty=np.zeros((H, W + 1), np.float32)),
        "missing K": dict(depth=d, K=None, pose=T),
        "bad K": dict(depth=d, K=np.eye(3)[:2], pose=T),
        "NaN K": dict(depth=d, K=np.full((3, 3), np.nan), pose=T),
        "NaN pose": dict(depth=d, K=K_SMALL, pose=nan_pose),
        "non-orthonormal pose": dict(depth=d, K=K_SMALL, pose=skew),
        "labels out of range": dict(depth=d, K=K_SMALL, pose=T, labels=np.full((H, W), 41, np.uint16)),
        "float labels": dict(depth=d, K=K_SMALL, pose=T, labels=lab.astype(np.float32)),
        "mm depth": dict(depth=(d * 1000).astype(np.uint16), K=K_SMALL, pose=T),
        "colour float": dict(depth=d, K=K_SMALL, pose=T, color=col.astype(np.float32)),
    }
    for name, kw in bad.items():
        with pytest.raises(MapInputError):
            m.integrate(**kw)
        assert m.frames_integrated == n0, name
        assert same_render(before, m.render(K_SMALL, T, W, H)), name
    assert m.stats()["frames_rejected"] == len(bad)
    # non-finite uncertainty / depth are a counted per-pixel drop, not an error
    unc = np.full((H, W), np.nan, np.float32)
    d2 = d.copy()
    d2[:10] = np.nan
    d2[10:20] = np.inf
    m.integrate(d2, K_SMALL, T, lab, unc)
    st = m.stats()
    assert st["dropped_nonfinite_uncertainty"] > 0 and st["invalid_depth_pixels"] >= 20 * W
    assert m.frames_integrated == n0 + 1


def test_depth_without_a_valid_pixel_is_refused_and_sparse_depth_integrates_per_pixel():
    m, scene, poses = box_map()
    T = poses[2]
    d, lab = scene.frame(T, K_SMALL, W, H)
    before = m.render(K_SMALL, T, W, H)
    n0, rejected = m.frames_integrated, m.stats()["frames_rejected"]
    for empty in (np.zeros_like(d), np.full_like(d, np.nan), np.full_like(d, 99.0)):   # 0, NaN, beyond depth_max
        with pytest.raises(NoValidDepthError, match="has no valid depth"):
            m.integrate(empty, K_SMALL, T, lab)
    assert m.frames_integrated == n0 and m.stats()["frames_rejected"] == rejected + 3
    assert same_render(before, m.render(K_SMALL, T, W, H))
    # Open3D's block search samples every 4th pixel of every 4th row; depth off that lattice still integrates
    odd_rows, odd_cols, nan_rows = d.copy(), d.copy(), d.copy()
    odd_rows[0::2] = 0
    odd_cols[:, 0::2] = 0
    nan_rows[0::2] = np.nan
    full = SemanticMap(voxel_size=m.voxel_size, num_classes=m.num_classes)
    full.integrate(d, K_SMALL, T, lab)
    n_full = len(full.surface().points)
    for sparse in (odd_rows, odd_cols, nan_rows):
        fresh = SemanticMap(voxel_size=m.voxel_size, num_classes=m.num_classes)
        fresh.integrate(sparse, K_SMALL, T, lab)
        assert fresh.frames_integrated == 1 and fresh.stats()["invalid_depth_pixels"] >= sparse.size // 2
        surface = fresh.surface()   # the voxels seen through the valid half of the pixels
        assert len(surface.points) > 0.2 * n_full
        assert set(np.unique(surface.labels)) <= {0, *np.unique(lab)}   # 0: no vote


def test_more_classes_and_label_zero():
    scene = BoxScene()
    T = orbit_poses()[0]
    d, lab = scene.frame(T, K_SMALL, W, H)
    m = SemanticMap(voxel_size=0.05, num_classes=45)
    novel = np.where(lab == LABEL_BOX, 44, 0).astype(np.uint16)  # only the box votes (class 44)
    m.integrate(d, K_SMALL, T, novel)
    r = m.render(K_SMALL, T, W, H)
    box = (lab == LABEL_BOX) & r.valid
    assert (r.labels[box] == 44).mean() > 0.9
    assert (r.labels[(lab != LABEL_BOX) & r.valid & (d > 0)] == 0).mean() > 0.9  # label 0 pixels never vote
    assert np.isnan(r.uncertainty[r.valid]).all()  # no uncertainty given


# ----------------------------------------------------------------------------------------------
# memory bounds, growth, clearing
# ----------------------------------------------------------------------------------------------

def test_map_full_raises_clear_error_and_keeps_map():
    scene = BoxScene()
    poses = orbit_poses()
    m = SemanticMap(voxel_size=0.05, block_count=120, initial_block_count=16)
    d, lab = scene.frame(poses[0], K_SMALL, W, H)
    with pytest.raises(MapFullError, match="block_count = 120") as e:
        for T in poses:
            d, lab = scene.frame(T, K_SMALL, W, H)
            m.integrate(d, K_SMALL, T, lab)
    assert "clear_radius" in str(e.value)
    st = m.stats()
    assert st["blocks_used"] <= 120 and st["blocks_allocated"] <= 120
    assert st["bytes_max"] == 120 * st["bytes_per_block"]


def test_growth_keeps_ids_and_values():
    scene = BoxScene()
    poses = orbit_poses()
    m = SemanticMap(voxel_size=0.05, initial_block_count=16)
    d, lab = scene.frame(poses[0], K_SMALL, W, H)
    m.integrate(d, K_SMALL, poses[0], lab)
    s0 = m.surface()
    cap0 = m.stats()["blocks_allocated"]
    for T in poses[3:9]:
        d, lab = scene.frame(T, K_SMALL, W, H)
        m.integrate(d, K_SMALL, T, lab)
    assert m.stats()["blocks_allocated"] > cap0
    assert np.array_equal(m.voxel_coords_of(s0.voxel_ids), s0.voxel_coords)
    assert (m.class_counts(s0.voxel_ids).sum(1) >= s0.votes).all()
    s1 = m.surface()
    common = np.intersect1d(s0.voxel_ids, s1.voxel_ids)
    assert len(common) > 0.5 * len(s0)
    c1 = s1.voxel_coords[s1.index_of(common)]
    c0 = s0.voxel_coords[s0.index_of(common)]
    assert np.array_equal(c0, c1)


def test_clear_radius_drops_far_blocks_and_never_reuses_ids():
    scene = BoxScene()
    poses = orbit_poses()
    m = SemanticMap(voxel_size=0.05, clear_radius=1.6)
    for T in poses:
        d, lab = scene.frame(T, K_SMALL, W, H)
        m.integrate(d, K_SMALL, T, lab)
    st = m.stats()
    assert st["blocks_cleared"] > 0 and st["blocks_ever"] == st["blocks_used"] + st["blocks_cleared"]
    keys = m.active_block_keys()
    bsize = m.voxel_size * m.block_resolution
    cam = poses[-1][:3, 3]
    assert (np.linalg.norm((keys + 0.5) * bsize - cam, axis=1) <= 1.6 + 1e-6).all()
    s = m.surface()
    assert len(np.unique(s.voxel_ids)) == len(s)
    assert len(np.unique(m.voxel_coords_of(s.voxel_ids), axis=0)) == len(s)


def test_stats_and_memory():
    m = SemanticMap(voxel_size=0.05, initial_block_count=64, block_count=1000)
    st = m.stats()
    assert st["blocks_used"] == 0 and st["blocks_allocated"] == 64
    # 40 uint16 counts + tsdf, weight, colour(3), unc mean, unc weight (float32) per voxel
    assert st["bytes_per_block"] == 512 * (80 + 4 + 4 + 12 + 4 + 4) + 20
    assert m.memory_bytes() == 64 * st["bytes_per_block"]
    with pytest.raises(MapInputError):
        SemanticMap(block_count=10**7)  # ids would overflow int32
    with pytest.raises(MapInputError):
        SemanticMap(voxel_size=-1)


def test_device_takes_open3d_and_torch_names() -> None:
    """One ``device`` setting serves torch and Open3D: both spellings name the same device."""
    assert {str(o3d_device(d)) for d in ("CPU:0", "cpu", "cpu:0", " CPU:0")} == {"CPU:0"}
    assert str(o3d_device("cuda")) == "CUDA:0" and str(o3d_device("cuda:1")) == "CUDA:1"
    assert str(SemanticMap(voxel_size=0.05, block_count=100, device="cpu").device) == "CPU:0"
    for bad in ("gpu", "cuda:x", "CUDA:-1"):
        with pytest.raises(MapInputError, match="device must be"):
            o3d_device(bad)


# ----------------------------------------------------------------------------------------------
# real sensor data
# ----------------------------------------------------------------------------------------------

def _read_7scenes(p, i):
    from PIL import Image

    d = np.asarray(Image.open(p / f"frame-{i:06d}.depth.png")).astype(np.float32) / 1000.0  # 65535 -> 65.5 m
    c = np.asarray(Image.open(p / f"frame-{i:06d}.color.jpg").convert("RGB"))
    T = np.loadtxt(p / f"frame-{i:06d}.pose.txt")
    return d, c, T


@pytest.mark.slow
def test_real_7scenes_depth_error():
    p = shared_path("7scenes-redkitchen-300")
    K = np.loadtxt(p / "camera-intrinsics.txt")
    m = SemanticMap(voxel_size=0.03)
    idx = list(range(0, 300, 4))
    for i in idx:
        d, c, T = _read_7scenes(p, i)
        m.integrate(d, K, T, color=c)  # raw: 0 and 65535 mm (65.5 m > depth_max) are invalid
    assert m.stats()["invalid_depth_pixels"] > 0
    errs, valid = [], []
    for i in idx[::8]:
        d, c, T = _read_7scenes(p, i)
        r = m.render(K, T, 640, 480)
        ok = r.valid & (d > 0) & (d < 5)
        valid.append(ok.sum() / max(((d > 0) & (d < 5)).sum(), 1))
        errs.append(np.abs(r.depth[ok] - d[ok]))
    assert np.median(np.concatenate(errs)) < m.voxel_size
    assert np.mean(valid) > 0.8
    s = m.surface()
    assert len(s) > 10000 and np.isfinite(s.points).all()


@pytest.mark.parametrize("dtype", [torch.float32, torch.int16, torch.uint16, torch.int64])
def test_gather_and_scatter_are_indexing(dtype: torch.dtype) -> None:
    """``tensors.gather`` / ``scatter_`` (what integration uses for speed) give exactly ``x[i]`` and ``x[i] = y``,
    uint16 (which index_select lacks) included."""
    g = torch.Generator().manual_seed(0)
    x = torch.randint(0, 30000, (1000, 3), generator=g).to(dtype)
    idx = torch.randperm(1000, generator=g)[:300]
    assert torch.equal(gather(x, idx).to(torch.int64), x.to(torch.int64)[idx])
    if dtype != torch.uint16:   # torch writes no uint16; the map writes its counts through an int16 view
        y, want = x.clone(), x.clone()
        vals = torch.randint(0, 30000, (300, 3), generator=g).to(dtype)
        scatter_(y, idx, vals)
        want[idx] = vals
        assert torch.equal(y, want)
