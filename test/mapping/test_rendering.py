"""Rendering the semantic map into camera poses: invalid values, ids, tiling, determinism."""

from __future__ import annotations

import numpy as np
import pytest
from box_room import K_SMALL, LABEL_BOX, BoxScene, H, W, box_map, look_at, orbit_poses, same_render

from scim_ros.errors import MapInputError
from scim_ros.mapping.mesh_cast import mesh_cast, pixel_rays
from scim_ros.mapping.pixel_voxels import ViewBlocks, fast_values, pixel_values
from scim_ros.mapping.raycast import raycast
from scim_ros.mapping.rendering import Rendering, frustum_blocks
from scim_ros.mapping.semantic_map import SemanticMap
from scim_ros.mapping.voxels import MAX_VOXEL_ID


@pytest.fixture(scope="module")
def boxmap():
    return box_map()


def _check_invalid_convention(r: Rendering) -> None:
    inv = ~r.valid
    assert (r.depth[inv] == 0).all() and (r.labels[inv] == 0).all()
    assert np.isnan(r.uncertainty[inv]).all() and (r.voxel_ids[inv] == -1).all()
    assert (r.depth[r.valid] > 0).all()


METHODS = ("mesh", "raycast")


@pytest.mark.parametrize("method", METHODS)
def test_dtypes_and_invalid_values(boxmap, method):
    m, _, poses = boxmap
    r = m.render(K_SMALL, poses[2], W, H, normals=True, method=method)
    assert r.depth.shape == (H, W) and r.depth.dtype == np.float32
    assert r.labels.dtype == np.uint16 and r.uncertainty.dtype == np.float32 and r.voxel_ids.dtype == np.int64
    assert r.normals.shape == (H, W, 3)
    assert 0.9 < r.valid.mean() < 1.0 + 1e-9
    _check_invalid_convention(r)
    n = r.normals[r.valid]
    assert (np.abs(np.linalg.norm(n, axis=1) - 1) < 1e-3).mean() > 0.99
    assert (n[:, 2] < 0).mean() > 0.95  # camera-frame normals face the camera
    ids32 = r.voxel_ids_int32()
    assert ids32.dtype == np.int32 and np.array_equal(ids32.astype(np.int64), r.voxel_ids)


def test_view_of_nothing_and_empty_map(boxmap):
    m, _, _ = boxmap
    away = look_at((30.0, 30.0, 30.0), (60.0, 60.0, 30.0))  # far outside the room, looking away
    r = m.render(K_SMALL, away, W, H)
    assert not r.valid.any()
    _check_invalid_convention(r)
    empty = SemanticMap(voxel_size=0.05)
    r = empty.render(K_SMALL, orbit_poses()[0], W, H)
    assert not r.valid.any()
    _check_invalid_convention(r)


@pytest.mark.parametrize("method", METHODS)
def test_partial_view_has_explicit_invalid_pixels(boxmap, method):
    m, scene, poses = boxmap
    # level view from a mapped pose: the upper part of the image sees never-observed wall
    T = look_at((2.0 + 0.9, 1.5, 1.4), (0.0, 1.5, 1.4))
    r = m.render(K_SMALL, T, W, H, method=method)
    _check_invalid_convention(r)
    assert 0.05 < r.valid.mean() < 0.95
    d, lab = scene.frame(T, K_SMALL, W, H)
    assert (r.labels[r.valid] == lab[r.valid]).mean() > 0.8


@pytest.mark.parametrize("method", METHODS)
def test_labels_without_votes_are_zero_and_uncertainty_nan(method):
    scene = BoxScene()
    T = orbit_poses()[0]
    d, lab = scene.frame(T, K_SMALL, W, H)
    m = SemanticMap(voxel_size=0.05)
    m.integrate(d, K_SMALL, T)  # geometry only
    r = m.render(K_SMALL, T, W, H, method=method)
    # one frame: marching cubes misses the cells at the edges of the observed band
    assert r.valid.mean() > (0.85 if method == "mesh" else 0.9)
    assert (r.labels == 0).all() and np.isnan(r.uncertainty).all()
    assert (r.voxel_ids[r.valid] >= 0).all()


@pytest.mark.parametrize("method", METHODS)
def test_other_resolution_and_odd_sizes(boxmap, method):
    m, scene, poses = boxmap
    K2 = K_SMALL.copy()
    K2[:2] *= 2
    K2[0, 2], K2[1, 2] = 2 * W / 2 - 0.5, 2 * H / 2 - 0.5
    r2 = m.render(K2, poses[1], 2 * W, 2 * H, method=method)
    d2, lab2 = scene.frame(poses[1], K2, 2 * W, 2 * H)
    ok = r2.valid & (d2 > 0)
    assert ok.mean() > 0.9 and (r2.labels[ok] == lab2[ok]).mean() > 0.9
    # sizes that are not multiples of 8 render every row and column
    r = m.render(K_SMALL, poses[1], W - 3, H - 5, method=method)
    assert r.depth.shape == (H - 5, W - 3)
    assert r.valid[-8:].mean() > 0.9 and r.valid[:, -8:].mean() > 0.9


def test_deterministic_and_tiling_agrees(boxmap):
    m, scene, poses = boxmap
    T = poses[0]
    assert same_render(m.render(K_SMALL, T, W, H, method="mesh"), m.render(K_SMALL, T, W, H, method="mesh"))
    a = m.render(K_SMALL, T, W, H, method="raycast")
    b = m.render(K_SMALL, T, W, H, method="raycast")
    assert same_render(a, b)
    cap = m.volume.fragment_capacity
    try:
        m.volume.fragment_capacity = 40  # pretend the fragment buffer is tiny: the view is split into tiles
        t = m.render(K_SMALL, T, W, H, method="raycast")
    finally:
        m.volume.fragment_capacity = cap
    assert np.array_equal(a.valid, t.valid)
    assert (a.voxel_ids == t.voxel_ids).mean() > 0.97
    d, _ = scene.frame(T, K_SMALL, W, H)
    ok = t.valid & (d > 0)
    assert np.median(np.abs(t.depth[ok] - d[ok])) < 0.4 * m.voxel_size


def test_render_many_and_ids(boxmap):
    m, _, poses = boxmap
    rs = list(m.render_many(K_SMALL, poses[:3], W, H))
    assert len(rs) == 3
    for r, T in zip(rs, poses[:3]):
        assert same_render(r, m.render(K_SMALL, T, W, H))
        assert r.voxel_ids.max() <= MAX_VOXEL_ID
    # the box is seen from every pose with the same ids (global, not per frame)
    box_ids = [set(np.unique(r.voxel_ids[r.labels == LABEL_BOX]).tolist()) for r in rs]
    assert len(box_ids[0] & box_ids[1]) > 10


def test_frustum_blocks_subset(boxmap):
    m, _, poses = boxmap
    fb = frustum_blocks(m.volume, K_SMALL, poses[0], W, H).numpy()
    allk = m.active_block_keys()
    assert 0 < len(fb) < len(allk)
    assert set(map(tuple, fb)) <= set(map(tuple, allk))


def test_bad_render_requests(boxmap):
    m, _, poses = boxmap
    for kw in (dict(K=None, pose=poses[0], width=W, height=H), dict(K=K_SMALL, pose=np.eye(3), width=W, height=H),
               dict(K=K_SMALL, pose=poses[0], width=0, height=H), dict(K=K_SMALL, pose=poses[0], width=2.5, height=H)):
        with pytest.raises(MapInputError):
            m.render(**kw)


# ----------------------------------------------------------------------------------------------
# the optimised voxel look-up against a straightforward reference (the pre-optimisation code)
# ----------------------------------------------------------------------------------------------

def _reference_values(m: SemanticMap, depth: np.ndarray, K: np.ndarray, pose: np.ndarray):
    """Per pixel (label, id, uncertainty) the plain way: float64 hit points, the cell's voxel by
    hash look-up, the first observed of the 8 nearest voxel centres when that one is unallocated
    or unobserved, and ``SemanticMap.lookup`` / ``linear_to_ids``."""
    import torch

    h, w = depth.shape
    labels = np.zeros(h * w, np.uint16)
    ids = np.full(h * w, -1, np.int64)
    unc = np.full(h * w, np.nan, np.float32)
    pix = np.flatnonzero(depth.reshape(-1) > 0)
    if pix.size == 0:
        return labels.reshape(h, w), ids.reshape(h, w), unc.reshape(h, w)
    z = depth.reshape(-1)[pix].astype(np.float64)
    u, v = (pix % w).astype(np.float64), (pix // w).astype(np.float64)
    pc = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    xv = torch.from_numpy((pc @ pose[:3, :3].T + pose[:3, 3]) / m.voxel_size)
    weight = torch.from_dlpack(m.grid.attribute("weight").to_dlpack()).reshape(-1)
    lin = m.volume.linear_of_cells(torch.floor(xv).to(torch.int64))
    bad = (lin < 0) | (weight[lin.clamp(min=0)] <= 0)
    for i in torch.nonzero(bad).reshape(-1).tolist():
        base = torch.floor(xv[i] - 0.5).to(torch.int64)
        cand = m.volume.linear_of_cells(torch.stack([base + torch.tensor([k & 1, (k >> 1) & 1, (k >> 2) & 1])
                                                      for k in range(8)]))
        good = [int(c) for c in cand if c >= 0 and weight[c] > 0]
        lin[i] = good[0] if good else -1
    ok = (lin >= 0).numpy()
    lab, _, un = m.lookup(lin[ok])
    labels[pix[ok]] = lab.numpy()
    ids[pix[ok]] = m.linear_to_ids(lin[ok]).numpy()
    unc[pix[ok]] = un.numpy()
    return labels.reshape(h, w), ids.reshape(h, w), unc.reshape(h, w)


def _raw_depth(m: SemanticMap, T: np.ndarray, w: int = W, h: int = H, method: str = "raycast") -> np.ndarray:
    if method == "mesh":
        return mesh_cast(m.volume, K_SMALL, T, w, h, m.render_weight_threshold, False)["depth"].numpy().copy()
    blocks = frustum_blocks(m.volume, K_SMALL, T, w, h)
    return raycast(m.volume, blocks, K_SMALL, T, w, h, m.render_weight_threshold, False)["depth"][:h, :w].numpy().copy()


def _assert_matches_reference(m: SemanticMap, T: np.ndarray, method: str = "raycast") -> int:
    """render() (fast and fast=False) == reference on the method's surface depth; returns the number
    of hit pixels the reference had to resolve with the 8-neighbour stencil or found no voxel for."""
    raw = _raw_depth(m, T, method=method)
    lab, ids, unc = _reference_values(m, raw, K_SMALL, T)
    for fast in (True, False):
        r = m.render(K_SMALL, T, W, H, fast=fast, method=method)
        np.testing.assert_array_equal(r.voxel_ids, ids)
        np.testing.assert_array_equal(r.labels, lab)
        np.testing.assert_array_equal(r.uncertainty, unc)  # NaN == NaN here
        np.testing.assert_array_equal(r.depth, np.where(ids >= 0, raw, 0).astype(np.float32))
    return int(((raw > 0) & (ids < 0)).sum())


@pytest.mark.parametrize("method", METHODS)
def test_fast_path_equals_reference(boxmap, method):
    m, _, poses = boxmap
    for T in poses[::4]:
        _assert_matches_reference(m, T, method)


def _few_frames_map(n: int, voxel_size: float) -> tuple[SemanticMap, BoxScene, list[np.ndarray]]:
    """The box room from the first ``n`` orbit poses only (much of it unobserved)."""
    scene = BoxScene()
    poses = orbit_poses()
    m = SemanticMap(voxel_size=voxel_size)
    for T in poses[:n]:
        d, lab = scene.frame(T, K_SMALL, W, H)
        m.integrate(d, K_SMALL, T, lab, lab.astype(np.float32) / 10.0)
    return m, scene, poses


def test_fast_path_equals_reference_with_unobserved_voxels():
    """A map from two frames: many hits land next to never-observed voxels (the fallback)."""
    m, _, poses = _few_frames_map(2, 0.04)
    import torch

    invalid = 0
    for T in (poses[1], poses[3], look_at((2.9, 1.5, 1.4), (0.0, 1.5, 1.4))):
        _assert_matches_reference(m, T, "mesh")
        invalid += _assert_matches_reference(m, T)
        raw = _raw_depth(m, T)
        vb = ViewBlocks(m.volume, frustum_blocks(m.volume, K_SMALL, T, W, H))
        lab, _, _ = fast_values(m.volume, vb, torch.from_numpy(raw), K_SMALL, T)
        assert 0 < int((lab < 0).sum()) < 0.05 * (raw > 0).sum()  # a few pixels go the float64 way
    assert invalid > 0  # hits with no observed voxel around: invalid pixels, depth 0


def test_float32_cells_decide_like_float64(boxmap):
    """Depths perturbed by tiny amounts and depths putting hit points exactly on cell faces:
    every pixel gets the float64 cell's voxel (undecided ones go the float64 way)."""
    import torch

    m, _, poses = boxmap
    rng = np.random.default_rng(0)
    T = poses[5]
    raw = _raw_depth(m, T)
    blocks = frustum_blocks(m.volume, K_SMALL, T, W, H)
    hit = raw > 0
    for trial in range(4):
        d = raw * (1 + rng.uniform(-1e-3, 1e-3, raw.shape)).astype(np.float32)
        if trial >= 2:
            # snap some hit points onto the face z = k * voxel_size (world) along their rays
            u, v = np.meshgrid(np.arange(W), np.arange(H))
            ray_z = (T[2, 0] * (u - K_SMALL[0, 2]) / K_SMALL[0, 0] + T[2, 1] * (v - K_SMALL[1, 2]) / K_SMALL[1, 1]
                     + T[2, 2])
            zw = T[2, 3] + d * ray_z
            face = np.round(zw / m.voxel_size) * m.voxel_size
            snap = hit & (np.abs(ray_z) > 0.1) & (rng.random(raw.shape) < 0.5)
            d = np.where(snap, ((face - T[2, 3]) / ray_z).astype(np.float32), d)
        d = np.where(hit, d, 0).astype(np.float32)
        if trial >= 2:
            lab, _, _ = fast_values(m.volume, ViewBlocks(m.volume, blocks), torch.from_numpy(d), K_SMALL, T)
            assert int((lab < 0).sum()) > 0.3 * snap.sum()  # points on a face are left to float64
        fast = pixel_values(m.volume, blocks, torch.from_numpy(d), K_SMALL, T, True)
        ref = _reference_values(m, d, K_SMALL, T)
        np.testing.assert_array_equal(fast[1].numpy().reshape(H, W), ref[1])
        np.testing.assert_array_equal(fast[0].numpy().view(np.uint16).reshape(H, W), ref[0])
        np.testing.assert_array_equal(fast[2].numpy().reshape(H, W), ref[2])


def test_labels_with_large_and_tied_counts():
    """uint16 counts above 32767 and ties (lowest class wins), and float32 counts, as lookup()."""
    import torch

    for counts_dtype in ("uint16", "float32"):
        m, _, poses = box_map(voxel_size=0.08, counts_dtype=counts_dtype)
        T = poses[0]
        r = m.render(K_SMALL, T, W, H)
        lin = m.volume.linear_of_coords(torch.as_tensor(m.voxel_coords_of(np.unique(r.voxel_ids[r.valid]))))
        cnt = torch.from_dlpack(m.grid.attribute("counts").to_dlpack()).reshape(-1, m.num_classes)
        rng = np.random.default_rng(1)
        pick = lin[torch.as_tensor(rng.random(lin.shape[0]) < 0.5)]
        if counts_dtype == "uint16":
            c16 = cnt.view(torch.int16)
            c16[pick, 4] = torch.tensor(40000 - 65536, dtype=torch.int16)   # 40000
            c16[pick[::2], 9] = torch.tensor(40000 - 65536, dtype=torch.int16)  # tie with class 5
            c16[pick[1::2], 2] = torch.tensor(39999 - 65536, dtype=torch.int16)
        else:
            cnt[pick, 4] = 40000.0
            cnt[pick[::2], 9] = 40000.0
        for method in METHODS:
            _assert_matches_reference(m, T, method)
        r = m.render(K_SMALL, T, W, H)
        assert (r.labels == 5).sum() > 50


def test_thread_overrides(boxmap):
    import open3d as o3d
    import torch

    m, _, poses = boxmap
    before = (torch.get_num_threads(), o3d.utility.get_max_threads())
    a = m.render(K_SMALL, poses[0], W, H)
    b = m.render(K_SMALL, poses[0], W, H, o3d_threads=2, torch_threads=1)
    assert same_render(a, b)
    assert (torch.get_num_threads(), o3d.utility.get_max_threads()) == before
    rs = list(m.render_many(K_SMALL, poses[:2], W, H, o3d_threads=2))
    assert same_render(rs[0], a)
    with pytest.raises(MapInputError):
        m.render(K_SMALL, poses[0], W, H, o3d_threads=0)


# ----------------------------------------------------------------------------------------------
# the mesh method (marching cubes + Embree) against the geometry and against the ray caster
# ----------------------------------------------------------------------------------------------

def test_mesh_method_is_accurate_and_covers_like_the_ray_caster(boxmap):
    m, scene, poses = boxmap
    assert m.render_method == "mesh"  # the default
    cover, err, acc = {k: [] for k in METHODS}, {k: [] for k in METHODS}, {k: [] for k in METHODS}
    for T in poses:
        d, lab = scene.frame(T, K_SMALL, W, H)
        for method in METHODS:
            r = m.render(K_SMALL, T, W, H, method=method)
            ok = r.valid & (d > 0)
            cover[method].append(r.valid.mean())
            err[method].append(np.median(np.abs(r.depth[ok] - d[ok])))
            acc[method].append((r.labels[ok] == lab[ok]).mean())
    vs = m.voxel_size
    # marching cubes interpolates the zero crossing; open3d's caster samples voxels: ~10x the error
    assert np.median(err["mesh"]) < 0.1 * vs and np.median(err["raycast"]) < 0.4 * vs
    assert np.median(err["mesh"]) < 0.5 * np.median(err["raycast"])
    assert np.mean(cover["mesh"]) > np.mean(cover["raycast"]) - 0.03  # cells with an unobserved corner
    assert np.mean(acc["mesh"]) > 0.95 and np.mean(acc["mesh"]) > np.mean(acc["raycast"]) - 0.02


def test_mesh_follows_the_map_and_its_copies(tmp_path):
    m, scene, poses = _few_frames_map(3, 0.05)
    T = poses[7]  # a view of mostly unmapped room
    before = m.render(K_SMALL, T, W, H)
    d, lab = scene.frame(T, K_SMALL, W, H)
    m.integrate(d, K_SMALL, T, lab, lab.astype(np.float32) / 10.0)
    after = m.render(K_SMALL, T, W, H)  # the cached surface is not reused after integrate
    assert after.valid.mean() > before.valid.mean() + 0.1
    assert same_render(after, m.render(K_SMALL, T, W, H, weight_threshold=m.render_weight_threshold))
    m.save(tmp_path / "map.npz")
    m2 = SemanticMap.load(tmp_path / "map.npz")
    assert m2.render_method == "mesh"
    assert same_render(after, m2.render(K_SMALL, T, W, H))
    # a higher weight threshold is a different surface (fewer cells), not the cached one
    assert m.render(K_SMALL, T, W, H, weight_threshold=3.0).valid.mean() < after.valid.mean()


def test_mesh_rays_use_integer_pixel_centres():
    T = look_at((0.3, -0.2, 1.0), (1.0, 2.0, 0.5))
    rays = pixel_rays(K_SMALL, T, W, H).numpy()
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    dirs = np.stack([(u - K_SMALL[0, 2]) / K_SMALL[0, 0], (v - K_SMALL[1, 2]) / K_SMALL[1, 1], np.ones((H, W))], -1)
    np.testing.assert_allclose(rays[..., 3:], dirs @ T[:3, :3].T, atol=1e-5)
    np.testing.assert_allclose(rays[..., :3], np.broadcast_to(T[:3, 3], (H, W, 3)), atol=1e-6)


def test_mesh_method_keeps_the_near_limit(boxmap):
    m, _, _ = boxmap
    # 5 cm above the box top (closer than depth_min = 0.1 m), looking down at it
    T = look_at((2.0, 1.5, 0.80), (2.0, 1.5, 0.0), up=(0, 1, 0))
    for method in METHODS:
        r = m.render(K_SMALL, T, W, H, method=method)
        assert (r.depth[r.valid] >= m.depth_min).all()
        if method == "mesh":  # the rays start inside the box, where nothing was observed
            assert not r.valid[H // 2 - 5:H // 2 + 5, W // 2 - 5:W // 2 + 5].any()


def test_render_method_errors(boxmap):
    m, _, poses = boxmap
    with pytest.raises(MapInputError, match="render method"):
        m.render(K_SMALL, poses[0], W, H, method="splat")
    with pytest.raises(MapInputError, match="render_method"):
        SemanticMap(render_method="splat")
