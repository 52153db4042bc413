"""Subsampling of observations: seeded, every k-th frame, only cells with a map hit."""

from __future__ import annotations

import numpy as np
import pytest

from scim_ros.discovery import samples as sm


def test_grid_and_cell_centres(make_record):
    r = make_record(0)
    assert r.grid_shape() == (6, 8)
    v, u = sm.cell_centres((6, 8), 48, 64)
    np.testing.assert_array_equal(v, [4, 12, 20, 28, 36, 44])
    np.testing.assert_array_equal(u[:2], [4, 12])
    r.features = None
    assert r.grid_shape() == (6, 8)
    r.color = np.zeros((50, 65, 3), np.uint8)
    assert r.grid_shape() == (7, 9)  # ceil like the network's output stride


def test_frame_cells_skip_cells_without_hit_and_use_centre(make_record):
    r = make_record(0)
    c = sm.frame_cells(r, record_pos=3)
    # columns 0..15 have no hit -> grid columns 0, 1 are left out
    assert len(c) == 6 * 6
    assert c.col.min() == 2
    assert np.all(c.record == 3)
    np.testing.assert_array_equal(c.u, (c.col * 8 + 4))
    np.testing.assert_array_equal(c.voxel_id, r.rendering.voxel_ids[c.v, c.u])


def test_frame_cells_fall_back_to_nearest_valid_pixel(make_record):
    r = make_record(0, hole=False)
    r.rendering.voxel_ids[4, 4] = -1  # centre of cell (0, 0) has no hit, its neighbours do
    c = sm.frame_cells(r)
    k = np.flatnonzero((c.row == 0) & (c.col == 0))[0]
    assert (c.v[k], c.u[k]) != (4, 4)
    assert abs(c.v[k] - 4) + abs(c.u[k] - 4) == 1
    assert c.voxel_id[k] >= 0


def test_backprojection_uses_rendered_depth_and_pose(make_record):
    r = make_record(0)
    c = sm.frame_cells(r)
    K = r.K
    x = (c.u - K[0, 2]) / K[0, 0] * 2.0
    np.testing.assert_allclose(c.point[:, 0], x + 1.0)
    np.testing.assert_allclose(c.point[:, 2], 2.0 + 3.0)


def test_draw_samples_is_seeded_and_per_frame(make_record):
    recs = [make_record(i) for i in range(12)]
    a = sm.draw_samples(recs, frame_step=5, samples_per_frame=10, seed=3)
    b = sm.draw_samples(recs, frame_step=5, samples_per_frame=10, seed=3)
    c = sm.draw_samples(recs, frame_step=5, samples_per_frame=10, seed=4)
    assert len(a) == 30
    np.testing.assert_array_equal(np.unique(a.frame), [0, 5, 10])
    np.testing.assert_array_equal(a.voxel_id, b.voxel_id)
    assert not np.array_equal(a.voxel_id, c.voxel_id)
    # a frame's draw does not depend on the other frames
    d = sm.draw_samples(recs[5:6], frame_step=1, samples_per_frame=10, seed=3)
    np.testing.assert_array_equal(d.voxel_id, a.voxel_id[a.frame == 5])
    assert np.all(a.voxel_id >= 0)
    # no cell twice in a frame
    key = a.frame * 10000 + a.row * 100 + a.col
    assert len(np.unique(key)) == len(a)


def test_samples_carry_rendered_and_predicted_values(make_record):
    recs = [make_record(i) for i in range(3)]
    s = sm.draw_samples(recs, frame_step=1, samples_per_frame=200, seed=0)
    assert len(s) == 3 * 36  # all valid cells when there are fewer than asked
    np.testing.assert_array_equal(s.rendered_label, np.where(s.u < 32, 1, 2))
    np.testing.assert_allclose(s.rendered_uncertainty, 0.1)
    np.testing.assert_array_equal(s.pred_label, s.rendered_label)
    np.testing.assert_allclose(s.entropy, 0.25)  # looked up at the entropy's own resolution
    assert s.point.shape == (len(s), 3) and np.isfinite(s.point).all()
    cells = s.cells()
    assert len(cells) == len(s) and not hasattr(cells, "descriptors")


def test_frames_with_features_are_the_sampled_ones(make_record):
    recs = [make_record(i, features=(i % 3 == 1)) for i in range(9)]
    assert sm.select_sample_frames(recs, 5) == [1, 4, 7]
    recs = [make_record(i, features=False) for i in range(9)]
    assert sm.select_sample_frames(recs, 4) == [0, 4, 8]


def test_bad_input(make_record):
    with pytest.raises(sm.SamplingError, match="no frame records"):
        sm.draw_samples([])
    with pytest.raises(sm.SamplingError, match="frame_step"):
        sm.draw_samples([make_record(0)], frame_step=0)
    r = make_record(0)
    r.rendering.voxel_ids = r.rendering.voxel_ids[:10]
    with pytest.raises(sm.SamplingError, match="voxel_ids has shape"):
        sm.frame_cells(r)


def test_frame_without_any_hit_gives_no_samples(make_record):
    r = make_record(0)
    r.rendering.voxel_ids[:] = -1
    s = sm.draw_samples([r], frame_step=1)
    assert len(s) == 0
