"""Rendering the semantic map into camera poses: invalid values, ids, tiling, determinism."""

from __future__ import annotations

import numpy as np
import pytest
from test_mapping import K_SMALL, LABEL_BOX, BoxScene, H, W, box_map, look_at, orbit_poses, same_render

from scim_ros.core.mapping import MAX_VOXEL_ID, MapInputError, SemanticMap
from scim_ros.core.rendering import Rendering, frustum_blocks, render, render_many


@pytest.fixture(scope="module")
def boxmap():
    return box_map()


def _check_invalid_convention(r: Rendering) -> None:
    inv = ~r.valid
    assert (r.depth[inv] == 0).all() and (r.labels[inv] == 0).all()
    assert np.isnan(r.uncertainty[inv]).all() and (r.voxel_ids[inv] == -1).all()
    assert (r.depth[r.valid] > 0).all()


def test_dtypes_and_invalid_values(boxmap):
    m, _, poses = boxmap
    r = m.render(K_SMALL, poses[2], W, H, normals=True)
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


def test_partial_view_has_explicit_invalid_pixels(boxmap):
    m, scene, poses = boxmap
    # level view from a mapped pose: the upper part of the image sees never-observed wall
    T = look_at((2.0 + 0.9, 1.5, 1.4), (0.0, 1.5, 1.4))
    r = m.render(K_SMALL, T, W, H)
    _check_invalid_convention(r)
    assert 0.05 < r.valid.mean() < 0.95
    d, lab = scene.frame(T, K_SMALL, W, H)
    assert (r.labels[r.valid] == lab[r.valid]).mean() > 0.8


def test_labels_without_votes_are_zero_and_uncertainty_nan():
    scene = BoxScene()
    T = orbit_poses()[0]
    d, lab = scene.frame(T, K_SMALL, W, H)
    m = SemanticMap(voxel_size=0.05)
    m.integrate(d, K_SMALL, T)  # geometry only
    r = m.render(K_SMALL, T, W, H)
    assert r.valid.mean() > 0.9
    assert (r.labels == 0).all() and np.isnan(r.uncertainty).all()
    assert (r.voxel_ids[r.valid] >= 0).all()


def test_other_resolution_and_odd_sizes(boxmap):
    m, scene, poses = boxmap
    K2 = K_SMALL.copy()
    K2[:2] *= 2
    K2[0, 2], K2[1, 2] = 2 * W / 2 - 0.5, 2 * H / 2 - 0.5
    r2 = m.render(K2, poses[1], 2 * W, 2 * H)
    d2, lab2 = scene.frame(poses[1], K2, 2 * W, 2 * H)
    ok = r2.valid & (d2 > 0)
    assert ok.mean() > 0.9 and (r2.labels[ok] == lab2[ok]).mean() > 0.9
    # sizes that are not multiples of 8 render every row and column
    r = m.render(K_SMALL, poses[1], W - 3, H - 5)
    assert r.depth.shape == (H - 5, W - 3)
    assert r.valid[-8:].mean() > 0.9 and r.valid[:, -8:].mean() > 0.9


def test_deterministic_and_tiling_agrees(boxmap):
    m, scene, poses = boxmap
    T = poses[0]
    a = m.render(K_SMALL, T, W, H)
    b = m.render(K_SMALL, T, W, H)
    assert same_render(a, b)
    cap = m._frag_capacity
    try:
        m._frag_capacity = 40  # pretend the fragment buffer is tiny: the view is split into tiles
        t = m.render(K_SMALL, T, W, H)
    finally:
        m._frag_capacity = cap
    assert np.array_equal(a.valid, t.valid)
    assert (a.voxel_ids == t.voxel_ids).mean() > 0.97
    d, _ = scene.frame(T, K_SMALL, W, H)
    ok = t.valid & (d > 0)
    assert np.median(np.abs(t.depth[ok] - d[ok])) < 0.4 * m.voxel_size


def test_render_many_and_ids(boxmap):
    m, _, poses = boxmap
    rs = list(render_many(m, K_SMALL, poses[:3], W, H))
    assert len(rs) == 3
    for r, T in zip(rs, poses[:3]):
        assert same_render(r, render(m, K_SMALL, T, W, H))
        assert r.voxel_ids.max() <= MAX_VOXEL_ID
    # the box is seen from every pose with the same ids (global, not per frame)
    box_ids = [set(np.unique(r.voxel_ids[r.labels == LABEL_BOX]).tolist()) for r in rs]
    assert len(box_ids[0] & box_ids[1]) > 10


def test_frustum_blocks_subset(boxmap):
    m, _, poses = boxmap
    fb = frustum_blocks(m, K_SMALL, poses[0], W, H).numpy()
    allk = m.active_block_keys()
    assert 0 < len(fb) < len(allk)
    assert set(map(tuple, fb)) <= set(map(tuple, allk))


def test_bad_render_requests(boxmap):
    m, _, poses = boxmap
    for kw in (dict(K=None, pose=poses[0], width=W, height=H), dict(K=K_SMALL, pose=np.eye(3), width=W, height=H),
               dict(K=K_SMALL, pose=poses[0], width=0, height=H), dict(K=K_SMALL, pose=poses[0], width=2.5, height=H)):
        with pytest.raises(MapInputError):
            m.render(**kw)
