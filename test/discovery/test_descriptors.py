"""Descriptor registry: shapes, normalisation, FPFH by global voxel id, foundation models (random weights)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from scim_ros.discovery import descriptors as ds
from scim_ros.discovery import samples as sm


def _plane_and_sphere(seed: int = 0) -> SimpleNamespace:
    """A surface: points of a plane and of a sphere, with shuffled, non-contiguous global ids."""
    rng = np.random.default_rng(seed)
    g = np.arange(0, 1.0, 0.02)
    px, py = np.meshgrid(g, g)
    plane = np.stack([px.ravel(), py.ravel(), np.zeros(px.size)], 1)
    n_plane = np.tile([0.0, 0.0, 1.0], (len(plane), 1))
    th = rng.uniform(0, np.pi, 2500)
    ph = rng.uniform(0, 2 * np.pi, 2500)
    d = np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)], 1)
    sphere = 0.15 * d + [0.5, 0.5, 0.5]
    pts = np.concatenate([plane, sphere])
    normals = np.concatenate([n_plane, d])
    ids = rng.permutation(len(pts)).astype(np.int64) * 7 + 100_000  # global, not row numbers
    return SimpleNamespace(points=pts, normals=normals, voxel_ids=ids, n_plane=len(plane))


def test_registry_names_and_errors():
    assert {"segmentation", "geometric", "visual", "dino", "imagenet"} <= set(ds.DESCRIPTORS)
    with pytest.raises(ds.DescriptorError, match="unknown descriptor"):
        ds.check_names(["segmentation", "sift"])
    with pytest.raises(ds.DescriptorError, match="no descriptors"):
        ds.check_names([])


def test_segmentation_and_visual_shapes_and_unit_norm(make_record):
    recs = [make_record(i) for i in range(3)]
    s = sm.draw_samples(recs, frame_step=1, samples_per_frame=10, seed=0)
    out = ds.compute_descriptors(["segmentation", "visual"], recs, s)
    assert out["segmentation"].shape == (30, 4)
    assert out["visual"].shape[0] == 30 and out["visual"].shape[1] == 6 + 8 + 10
    for v in out.values():
        np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0, rtol=1e-5)
    # the segmentation descriptor is the normalised feature vector at the cell
    r = recs[int(s.record[0])]
    f = r.features[:, s.row[0], s.col[0]]
    np.testing.assert_allclose(out["segmentation"][0], f / np.linalg.norm(f), rtol=1e-5)


def test_missing_features_use_features_fn_or_fail_clearly(make_record):
    rec = make_record(0, features=False)
    cells = sm.frame_cells(rec)
    with pytest.raises(ds.DescriptorError, match="no features"):
        ds.compute_descriptors(["segmentation"], [rec], cells)
    calls = []

    def fn(r):
        calls.append(r.index)
        return np.ones((5, 6, 8), np.float32)

    ctx = ds.DescriptorContext(features_fn=fn)
    out = ds.compute_descriptors(["segmentation"], [rec], cells, context=ctx)
    assert out["segmentation"].shape == (len(cells), 5) and calls == [0]


def test_visual_separates_colour_and_texture():
    H, W = 32, 64
    img = np.zeros((H, W, 3), np.uint8)
    img[:, :32] = (200, 30, 30)                               # flat red
    img[:, 32:] = np.where((np.arange(32) // 2) % 2, 255, 0)[None, :, None]  # stripes
    v = np.array([8, 24, 8, 24])
    u = np.array([8, 8, 48, 56])
    d = ds.visual_descriptor(img, v, u, patch=16)
    same = np.linalg.norm(d[0] - d[1])
    other = np.linalg.norm(d[0] - d[2])
    assert same < 1e-5 and other > 0.5
    assert np.linalg.norm(d[2] - d[3]) < 0.2
    # dark vs bright grey differ, though both are flat
    g = np.zeros((16, 32, 3), np.uint8)
    g[:, 16:] = 230
    g[:, :16] = 20
    e = ds.visual_descriptor(g, np.array([8, 8]), np.array([8, 24]), patch=16)
    assert np.linalg.norm(e[0] - e[1]) > 0.3


def test_lab_and_lbp_reference_values():
    lab = ds.rgb_to_lab(np.array([[255, 255, 255], [0, 0, 0], [255, 0, 0]], np.uint8))
    np.testing.assert_allclose(lab[0], [100, 0, 0], atol=0.1)
    np.testing.assert_allclose(lab[1], [0, 0, 0], atol=0.1)
    np.testing.assert_allclose(lab[2], [53.24, 80.09, 67.20], atol=0.1)
    flat = ds.lbp_codes(np.zeros((5, 5)))
    assert np.all(flat == 8)  # every neighbour >= centre
    spot = np.zeros((3, 3))
    spot[1, 1] = 1
    assert ds.lbp_codes(spot)[1, 1] == 0


def test_fpfh_is_looked_up_by_global_voxel_id():
    surf = _plane_and_sphere()
    index = ds.build_geometric_index(surf, ds.DescriptorSettings(geometric_radius=0.1))
    assert index.features.shape == (len(surf.points), 33)
    np.testing.assert_allclose(np.linalg.norm(index.features, axis=1), 1.0, rtol=1e-5)
    pick = np.array([5, 1500, len(surf.points) - 1, 42])
    desc, found = index.lookup(surf.voxel_ids[pick], np.full((4, 3), np.nan))
    assert found.all()
    np.testing.assert_array_equal(desc, index.features[pick])
    # an unknown id falls back to the nearest surface point; no id and no point -> zeros
    desc2, found2 = index.lookup(np.array([-1, 3]), np.array([surf.points[7] + 1e-4, [np.nan] * 3]))
    assert not found2.any()
    np.testing.assert_array_equal(desc2[0], index.features[7])
    assert np.all(desc2[1] == 0)
    # plane points look alike, and unlike sphere points
    plane = index.features[200:210]
    sphere = index.features[surf.n_plane + 10:surf.n_plane + 20]
    d_pp = np.linalg.norm(plane[:, None] - plane[None], axis=-1).mean()
    d_ps = np.linalg.norm(plane[:, None] - sphere[None], axis=-1).mean()
    assert d_pp < d_ps


def test_geometric_rejects_repeating_ids():
    surf = _plane_and_sphere()
    surf.voxel_ids = np.arange(len(surf.points)) % 100  # ids that repeat across blocks
    with pytest.raises(ds.DescriptorError, match="global"):
        ds.build_geometric_index(surf)
    with pytest.raises(ds.DescriptorError, match="surface"):
        ds.build_geometric_index(None)


def test_geometric_descriptor_through_registry(make_record):
    surf = _plane_and_sphere()
    rec = make_record(0, hole=False)
    rec.rendering.voxel_ids[:] = surf.voxel_ids[np.arange(48 * 64).reshape(48, 64) % len(surf.voxel_ids)]
    cells = sm.frame_cells(rec)
    ctx = ds.DescriptorContext(surface=surf)
    out = ds.compute_descriptors(["geometric"], [rec], cells, context=ctx)["geometric"]
    index = ctx.cache["geometric"]
    rows = np.arange(48 * 64).reshape(48, 64)[cells.v, cells.u] % len(surf.voxel_ids)
    np.testing.assert_array_equal(out, index.features[rows])


def test_non_finite_descriptor_is_named(make_record):
    rec = make_record(0)
    rec.features[0, 2, 3] = np.nan
    cells = sm.frame_cells(rec)
    with pytest.raises(ds.DescriptorError, match="'segmentation'"):
        ds.compute_descriptors(["segmentation"], [rec], cells)


def test_imagenet_normalisation():
    x = ds.imagenet_normalise(np.full((2, 2, 3), 255, np.uint8))
    exp = (1 - np.array(ds.IMAGENET_MEAN)) / np.array(ds.IMAGENET_STD)
    np.testing.assert_allclose(x[0, :, 0, 0].numpy(), exp, rtol=1e-5)


@pytest.mark.slow
def test_foundation_models_shapes_with_random_weights(make_record, tmp_path):
    torch.manual_seed(0)
    vit = ds.build_dino_vits16()
    p = tmp_path / "dino.pth"
    torch.save(vit.state_dict(), p)
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 255, (40, 56, 3), dtype=np.uint8)
    fmap, Hp, Wp = ds.foundation_feature_map(vit, rgb, 16)
    assert tuple(fmap.shape) == (1, 384, 3, 4) and (Hp, Wp) == (48, 64)
    resnet = ds.build_imagenet_resnet("resnet50")
    sd = resnet.state_dict()
    sd["fc.weight"] = torch.zeros(1000, 2048)  # torchvision checkpoints carry the classifier: ignored
    sd["fc.bias"] = torch.zeros(1000)
    q = tmp_path / "resnet50.pth"
    torch.save(sd, q)
    rmap, Hr, Wr = ds.foundation_feature_map(ds.build_imagenet_resnet("resnet50", q), rgb, 32)
    assert tuple(rmap.shape) == (1, 2048, 2, 2) and (Hr, Wr) == (64, 64)
    rec = make_record(0, H=40, W=56)
    rec.color = rgb
    cells = sm.frame_cells(rec)
    ctx = ds.DescriptorContext(settings=ds.DescriptorSettings(dino_weights=str(p), resnet_weights=str(q),
                                                              resnet_arch="resnet50"))
    out = ds.compute_descriptors(["dino", "imagenet"], [rec], cells, context=ctx)
    assert out["dino"].shape == (len(cells), 384) and out["imagenet"].shape == (len(cells), 2048)
    np.testing.assert_allclose(np.linalg.norm(out["dino"], axis=1), 1.0, rtol=1e-4)
    # the loaded weights are the saved ones
    np.testing.assert_array_equal(ctx.cache["dino"].pos_embed.detach().numpy(), vit.pos_embed.detach().numpy())


def test_foundation_weights_errors(make_record, tmp_path):
    rec = make_record(0)
    cells = sm.frame_cells(rec)
    with pytest.raises(ds.DescriptorError, match="dino_weights"):
        ds.compute_descriptors(["dino"], [rec], cells)
    bad = tmp_path / "bad.pth"
    torch.save({"foo": torch.zeros(1)}, bad)
    with pytest.raises(ds.DescriptorError, match="do not fit"):
        ds.build_dino_vits16(bad)
    with pytest.raises(ds.DescriptorError, match="do not exist"):
        ds.build_imagenet_resnet("resnet50", tmp_path / "missing.pth")


def test_visual_patch_means_do_not_depend_on_the_other_cells() -> None:
    """The patch means come from an integral image at the patches' borders only: a cell's descriptor is the
    same alone as among a frame's other cells, and equals the plain mean over its patch (clipped at the edges)."""
    rng = np.random.default_rng(3)
    img = (rng.random((48, 64, 3)) * 256).astype(np.uint8)
    v, u = rng.integers(-4, 52, 40), rng.integers(-4, 68, 40)
    together = ds.visual_descriptor(img, v, u, patch=16)
    alone = np.concatenate([ds.visual_descriptor(img, v[i:i + 1], u[i:i + 1], patch=16) for i in range(len(v))])
    np.testing.assert_allclose(together, alone, rtol=0, atol=1e-6)
    maps = ds.visual_maps(img).astype(np.float64)
    lab_mean = np.stack([maps[max(0, a - 8):max(1, min(48, a + 8)), max(0, b - 8):max(1, min(64, b + 8)), :3]
                         .reshape(-1, 3).mean(0) for a, b in zip(v, u)])
    # the first three entries are the Lab mean before the final L2 normalisation: compare directions
    np.testing.assert_allclose(together[:, :3] / np.linalg.norm(together[:, :3], axis=1, keepdims=True),
                               lab_mean / np.linalg.norm(lab_mean, axis=1, keepdims=True), atol=1e-5)
