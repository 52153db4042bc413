"""Synthetic scene generator: determinism, novel classes, label validity, depth realism, trajectories."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scim_ros.data.classes import NOVEL_CLASS_IDS
from scim_ros.data.scene import Scene
from scim_ros.errors import SynthError
from scim_ros.synth.cache import cached_scene
from scim_ros.synth.furniture import build_room
from scim_ros.synth.generator import check_scene_size, generate_scene, parse_novel
from scim_ros.synth.trajectory import is_free, make_trajectory


def _load(folder):
    sc = Scene.open(folder)
    return sc, list(sc.frames())


@pytest.fixture(scope="module")
def all_novel():
    return cached_scene(5, novel=("television", "books", "towel"), n_frames=30, width=128, height=96)


def test_same_seed_gives_identical_files(tmp_path):
    a = generate_scene(tmp_path / "a", 11, n_frames=6, width=96, height=72, trajectories=1)
    b = generate_scene(tmp_path / "b", 11, n_frames=6, width=96, height=72, trajectories=1, batch=4, pipeline=False)
    files_a = sorted(p.relative_to(a[0]) for p in a[0].rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b[0]) for p in b[0].rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) > 6 * 5
    for rel in files_a:
        assert (a[0] / rel).read_bytes() == (b[0] / rel).read_bytes(), rel
    c = generate_scene(tmp_path / "c", 12, n_frames=6, width=96, height=72, trajectories=1)
    assert (c[0] / "color" / "0.jpg").read_bytes() != (a[0] / "color" / "0.jpg").read_bytes()


def test_all_novel_classes_appear_and_labels_are_valid(all_novel):
    seen = set()
    for folder in all_novel:
        sc, frames = _load(folder)
        meta = json.loads((folder / "scene_meta.json").read_text())
        assert meta["novel_present"] == [23, 25, 27] and meta["seed"] == 5
        for f in frames:
            assert f.labels.dtype == np.uint16 and f.labels.shape == (96, 72)[::-1] or f.labels.shape == (96, 128)
            assert f.labels.min() >= 1 and f.labels.max() <= 40  # closed room: every pixel is a class
            assert f.instances.max() >= 1
            seen |= set(np.unique(f.labels).tolist())
    assert set(NOVEL_CLASS_IDS) <= seen
    assert {1, 2} <= seen  # walls and floor


@pytest.mark.slow
def test_novel_objects_visible_often(tmp_path):
    for novel in ("television", "books", "towel"):
        folders = cached_scene(7, novel=(novel,), n_frames=40, width=96, height=72)
        cid = parse_novel(novel)[0]
        for folder in folders:
            _, frames = _load(folder)
            share = np.array([np.mean(f.labels == cid) for f in frames])
            assert np.mean(share >= 0.02) >= 0.3, (novel, folder.name, share.round(3))
            others = set(NOVEL_CLASS_IDS) - {cid}
            assert not any(np.isin(f.labels, list(others)).any() for f in frames)


def test_no_novel_scene_for_pretraining(tmp_path):
    (folder,) = generate_scene(tmp_path, 1000, novel=(), n_frames=8, width=96, height=72, trajectories=1)
    _, frames = _load(folder)
    assert not any(np.isin(f.labels, NOVEL_CLASS_IDS).any() for f in frames)
    assert json.loads((folder / "scene_meta.json").read_text())["novel_present"] == []


def test_depth_is_kinect_like(all_novel):
    _, frames = _load(all_novel[0])
    valid = np.array([np.mean(f.depth > 0) for f in frames])
    assert 0.6 < valid.mean() < 0.99
    d = np.concatenate([f.depth[f.depth > 0] for f in frames])
    assert d.min() >= 0.35 and d.max() <= 5.0
    np.testing.assert_allclose(d * 1000, np.round(d * 1000), atol=1e-2)  # mm quantisation
    # noise: neighbouring pixels on flat surfaces differ by more than the quantisation alone
    f = frames[0]
    dz = np.abs(np.diff(f.depth, axis=1))[(f.depth[:, 1:] > 0) & (f.depth[:, :-1] > 0)]
    assert np.median(dz) > 0.0005


def test_trajectories_differ_and_are_smooth(all_novel):
    s0, f0 = _load(all_novel[0])
    s1, f1 = _load(all_novel[1])
    assert s0.name.endswith("_00") and s1.name.endswith("_01")
    p0 = np.array([f.pose[:3, 3] for f in f0])
    p1 = np.array([f.pose[:3, 3] for f in f1])
    assert np.mean(np.linalg.norm(p0 - p1, axis=1)) > 0.3
    for frames, pos in ((f0, p0), (f1, p1)):
        step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
        assert step.max() < 4 * np.median(step) + 0.05  # no jumps
        for f in frames:
            R = f.pose[:3, :3]
            np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-5)
            assert np.linalg.det(R) > 0.99
            assert R[2, 1] < -0.5  # camera y (down) points down in the z-up world
        # camera stays inside the room
        L, W, H = json.loads((all_novel[0] / "scene_meta.json").read_text())["room_size"]
        assert np.all((pos[:, 0] > 0) & (pos[:, 0] < L) & (pos[:, 1] > 0) & (pos[:, 1] < W))
    # same room: the same objects in both
    m0 = json.loads((all_novel[0] / "scene_meta.json").read_text())
    m1 = json.loads((all_novel[1] / "scene_meta.json").read_text())
    assert m0["objects"] == m1["objects"] and m0["trajectory_kind"] != m1["trajectory_kind"]


def test_depth_agrees_with_geometry(all_novel):
    """Back-projected depth of two frames lands on the same world surfaces (poses and K are consistent)."""
    sc, frames = _load(all_novel[0])
    K = sc.K
    i = int(np.argmax([np.dot(f.pose[:3, 2], g.pose[:3, 2]) for f, g in zip(frames, frames[1:])]))
    a, b = frames[i], frames[i + 1]
    v, u = np.nonzero(a.depth > 0)
    z = a.depth[v, u]
    pc = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], 1)
    pw = pc @ a.pose[:3, :3].T + a.pose[:3, 3]
    Tb = np.linalg.inv(b.pose)
    pb = pw @ Tb[:3, :3].T + Tb[:3, 3]
    ub = np.round(K[0, 0] * pb[:, 0] / pb[:, 2] + K[0, 2]).astype(int)
    vb = np.round(K[1, 1] * pb[:, 1] / pb[:, 2] + K[1, 2]).astype(int)
    ok = (pb[:, 2] > 0.3) & (ub >= 0) & (ub < sc.width) & (vb >= 0) & (vb < sc.height)
    zb = b.depth[vb[ok], ub[ok]]
    good = zb > 0
    err = np.abs(zb[good] - pb[ok, 2][good])
    assert ok.mean() > 0.3 and np.median(err) < 0.02


def test_bad_novel_name_is_an_error(tmp_path):
    with pytest.raises((ValueError, KeyError)):
        generate_scene(tmp_path, 0, novel=("chair",), n_frames=2, width=32, height=24)
    with pytest.raises(KeyError):
        parse_novel(["unicorn"])


@pytest.mark.parametrize("kw, needle", [(dict(width=100_000, height=100_000), "width must be in 8..4096"),
                                        (dict(height=7), "height must be in 8..4096"),
                                        (dict(n_frames=0), "frames per trajectory must be in 1..100000"),
                                        (dict(trajectories=101), "trajectories must be in 1..100")])
def test_sizes_out_of_range_are_refused_before_any_work(tmp_path, kw, needle):
    args = {"n_frames": 2, "width": 32, "height": 24, "trajectories": 1, **kw}
    with pytest.raises(SynthError, match=needle):
        check_scene_size(*(args[k] for k in ("n_frames", "width", "height", "trajectories")))
    with pytest.raises(SynthError, match=needle):
        generate_scene(tmp_path / "s", 0, **args)
    assert not (tmp_path / "s").exists()


def test_trajectory_rotation_is_smooth_at_full_length():
    """300-frame trajectories (poses only, no rendering): small per-frame turns and moves, free space."""
    for seed in (0, 3):
        room = build_room(seed, [23, 25, 27])
        for traj, kind in enumerate(("orbit", "wander")):
            P = make_trajectory(room, np.random.default_rng([seed, 1, traj]), 300, kind)
            fwd = P[:, :3, 2]
            ang = np.degrees(np.arccos(np.clip(np.sum(fwd[1:] * fwd[:-1], 1), -1, 1)))
            step = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
            assert ang.max() < 12 and ang.mean() < 3, (seed, kind, ang.max(), ang.mean())
            assert step.max() < 0.1
            assert np.mean([is_free(room, p, margin=0.0) for p in P[:, :3, 3]]) > 0.9


@pytest.mark.slow
def test_parallel_workers_give_the_same_files(tmp_path):
    a = generate_scene(tmp_path / "a", 21, novel=("towel",), n_frames=4, width=64, height=48, workers=1)
    b = generate_scene(tmp_path / "b", 21, novel=("towel",), n_frames=4, width=64, height=48, workers=2, threads=1)
    for fa, fb in zip(a, b):
        for p in sorted(fa.rglob("*")):
            if p.is_file():
                assert p.read_bytes() == (fb / p.relative_to(fa)).read_bytes(), p
