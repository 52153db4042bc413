"""The renderer: ray-casts a room with Open3D's ``RaycastingScene`` into labels, instances, depth and colour
as an RGB-D sensor would see them.

Each hit triangle maps to its part (class, instance, material). Colour gets Lambertian shading from the
ceiling lights, a bezel highlight, vignetting, the room's white balance, exposure and sensor noise; depth
gets Kinect-like noise (sigma ~ z^2), holes (random, grazing angles, edges, glass) and mm quantisation.
Open3D is imported when a :class:`Renderer` is built, so importing this module stays light.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from scim_ros.synth.materials import EMISSIVE, M_BEZEL, M_WINDOW, albedo
from scim_ros.synth.noise import vnoise_exact
from scim_ros.synth.room import Room, part_mesh

# range of valid depth of the simulated sensor (metres)
MAX_RANGE_M = 5.0
MIN_RANGE_M = 0.35


def intrinsics(width: int, height: int) -> np.ndarray:
    """ScanNet-like pinhole (fx = fy = 0.9 W, about 58 degrees horizontal field of view)."""
    f = 0.9 * width
    return np.array([[f, 0.0, (width - 1) / 2], [0.0, f, (height - 1) / 2], [0.0, 0.0, 1.0]])


class Renderer:
    """Ray-casts a :class:`Room`: labels, instances, depth (clean) and colour (shaded, noisy)."""

    def __init__(self, room: Room, width: int, height: int, threads: int = 0):
        import open3d as o3d

        self.room, self.width, self.height, self.threads = room, width, height, threads
        self.K = intrinsics(width, height)
        verts, tris, owner = [], [], []
        off = 0
        for i, p in enumerate(room.parts):
            v, t = part_mesh(p)
            verts.append(v)
            tris.append(t + off)
            owner.append(np.full(len(t), i))
            off += len(v)
        self._o3d = o3d
        self.scene = o3d.t.geometry.RaycastingScene(nthreads=threads) if _accepts_nthreads(o3d) else \
            o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(np.concatenate(verts).astype(np.float32)),
                                 o3d.core.Tensor(np.concatenate(tris).astype(np.uint32)))
        self.tri_part = np.concatenate(owner).astype(np.int32)
        P = room.parts
        self.p_cls = np.array([p.cls for p in P], np.uint16)
        self.p_inst = np.array([p.inst for p in P], np.uint16)
        self.p_mat = np.array([p.mat for p in P], np.int16)
        # packed per-part arrays so that each pixel needs one gather: geometry and material parameters
        self.p_geo = np.array([[*p.center, math.cos(p.yaw), math.sin(p.yaw), *p.size] for p in P], np.float32)
        look = np.array([[*p.c1, *p.c2, *p.prm] for p in P], np.float32)
        self.p_look_cols = [np.ascontiguousarray(look[:, k]) for k in range(look.shape[1])]
        self.p_geo_cols = [np.ascontiguousarray(self.p_geo[:, k]) for k in range(self.p_geo.shape[1])]
        self.p_seed = np.array([p.seed for p in P], np.int64)
        self.p_emit = np.array([EMISSIVE.get(p.mat, 0.0) for p in P], np.float32)
        self.p_glass = np.array([p.mat == M_WINDOW for p in P], bool)
        u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
        Kinv = np.linalg.inv(self.K)
        dc = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], 1) @ Kinv.T
        self.dirs_cam = dc.astype(np.float32)
        self.inv_dir_norm = (1.0 / np.linalg.norm(dc, axis=1)).astype(np.float32)
        yy, xx = np.mgrid[0:height, 0:width]
        r2 = ((xx - width / 2) ** 2 + (yy - height / 2) ** 2) / ((width / 2) ** 2 + (height / 2) ** 2)
        self.vignette = (1.0 - 0.25 * r2).astype(np.float32).ravel()
        # display gamma as a lookup table on 12-bit linear values (cheaper than pow per pixel)
        cell = 6.0 * width / 320.0  # dropout blobs of ~6 px at 320x240
        self._px, self._py = xx / cell, yy / cell
        self.gamma_lut = (np.linspace(0, 1, 4096) ** (1 / 1.1) * 255 + 0.5).astype(np.uint8)

    # ---- geometry
    def cast(self, poses: np.ndarray) -> dict[str, np.ndarray]:
        """Cast all pixels of a batch of camera-to-world poses; arrays flattened per frame (B, H*W)."""
        B, N = len(poses), self.dirs_cam.shape[0]
        R = poses[:, :3, :3].astype(np.float32)
        rays = np.empty((B, N, 6), np.float32)
        np.matmul(self.dirs_cam[None], R.transpose(0, 2, 1), out=rays[:, :, 3:])
        rays[:, :, :3] = poses[:, None, :3, 3].astype(np.float32)
        ans = self.scene.cast_rays(self._o3d.core.Tensor.from_numpy(rays.reshape(-1, 6)), nthreads=self.threads)
        t = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy()
        nrm = ans["primitive_normals"].numpy()
        hit = np.isfinite(t)
        if hit.all():
            part = self.tri_part[prim]
        else:
            part = np.where(hit, self.tri_part[np.where(hit, prim, 0)], -1)
            t = np.where(hit, t, 0)
        return {"t": t.reshape(B, N), "part": part.reshape(B, N), "normal": nrm.reshape(B, N, 3),
                "dirs": rays[:, :, 3:].reshape(B, N, 3), "origin": poses[:, :3, 3]}

    # ---- appearance
    def render(self, poses: np.ndarray, rngs: Sequence[np.random.Generator], exposure: Sequence[float]) -> list[dict]:
        """Render a batch of frames; ``rngs`` (one per frame) drive the sensor noise."""
        g = self.cast(poses)
        B, N = g["t"].shape
        part = g["part"].reshape(-1)
        t = g["t"].reshape(-1)
        dirs = g["dirs"].reshape(-1, 3)
        nrm = g["normal"].reshape(-1, 3)
        dot = np.einsum("ij,ij->i", nrm, dirs)
        nrm = nrm * np.where(dot > 0, np.float32(-1), np.float32(1))[:, None]
        cos_inc = (np.abs(dot).reshape(B, N) * self.inv_dir_norm[None]).reshape(B, N)
        pts = dirs * t[:, None]
        pts.reshape(B, N, 3)[:] += g["origin"].astype(np.float32)[:, None, :]
        hit = part >= 0
        all_hit = bool(hit.all())
        hi = slice(None) if all_hit else np.nonzero(hit)[0]
        ph, nh, pp = (pts, nrm, part) if all_hit else (pts[hi], nrm[hi], part[hi])
        alb = albedo(pp, ph, nh, self.p_mat, self.p_geo_cols, self.p_look_cols, self.p_seed)
        # Lambertian shading from the ceiling lights + ambient, mild distance falloff
        shade = np.full(len(pp), 0.38, np.float32)
        k = np.float32(0.75 / len(self.room.lights) ** 0.5)
        for lp in self.room.lights.astype(np.float32):
            ldir = lp - ph
            dist2 = np.einsum("ij,ij->i", ldir, ldir)
            lam = np.einsum("ij,ij->i", nh, ldir) / np.sqrt(dist2)
            shade += k * np.maximum(lam, 0) / (1.0 + 0.06 * dist2)
        # glossy bezel highlight (Blinn-Phong towards the camera)
        bez = np.nonzero(self.p_mat[pp] == M_BEZEL)[0]
        if len(bez):
            lp = self.room.lights[0].astype(np.float32)
            db = (dirs if all_hit else dirs[hi])[bez]
            vdir = -db / np.linalg.norm(db, axis=1, keepdims=True)
            ldir = lp - ph[bez]
            ldir /= np.linalg.norm(ldir, axis=1, keepdims=True)
            h = vdir + ldir
            h /= np.linalg.norm(h, axis=1, keepdims=True)
            spec = np.maximum(0, np.einsum("ij,ij->i", nh[bez], h)) ** 30
            alb[bez] += 0.5 * spec[:, None]
        emit = self.p_emit[pp]
        alb *= (shade * (1 - emit) + emit)[:, None]
        if all_hit:
            rgb = alb
        else:
            rgb = np.zeros((B * N, 3), np.float32)
            rgb[hi] = alb
        rgb = rgb.reshape(B, N, 3)
        rgb *= self.vignette[None, :, None]
        rgb *= self.room.tint.astype(np.float32)
        depth_z = t.reshape(B, N)
        pb_all = part.reshape(B, N)
        safe = np.maximum(pb_all, 0)
        glass = self.p_glass[safe] & (pb_all >= 0)
        labels_all = np.where(pb_all >= 0, self.p_cls[safe], 0).astype(np.uint16)
        inst_all = np.where(pb_all >= 0, self.p_inst[safe], 0).astype(np.uint16)
        out = []
        for b in range(B):
            rng = rngs[b]
            img = rgb[b] * np.float32(exposure[b] * 4095)
            img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(0.012 * 4095)
            np.clip(img, 0, 4095, out=img)
            color = self.gamma_lut[img.astype(np.int16)].reshape(self.height, self.width, 3)
            depth = self._depth_noise(depth_z[b], cos_inc[b], glass[b], rng)
            out.append({"color": color, "depth": depth,
                        "labels": labels_all[b].reshape(self.height, self.width),
                        "instances": inst_all[b].reshape(self.height, self.width)})
        return out

    def _depth_noise(self, z: np.ndarray, cos_inc: np.ndarray, glass: np.ndarray, rng: np.random.Generator
                     ) -> np.ndarray:
        """Kinect-like depth: sigma = 1.2 mm + 1.9 mm (z - 0.4)^2, holes, mm quantisation, range limits."""
        H, W = self.height, self.width
        z = z.reshape(H, W).astype(np.float32)
        sigma = 0.0012 + 0.0019 * (z - 0.4) ** 2
        d = z + rng.normal(0, 1, z.shape).astype(np.float32) * sigma
        bad = (z < MIN_RANGE_M) | (z > MAX_RANGE_M) | ~np.isfinite(z)
        # grazing angles: dropout probability rising below ~15 degrees incidence
        cinc = cos_inc.reshape(H, W)
        bad |= rng.random(z.shape) < np.clip((0.22 - cinc) / 0.15, 0, 1)
        # depth edges: the far side of a discontinuity loses its measurement (IR shadow) with p = 0.6
        dz = np.zeros_like(z)
        dz[:, 1:] = np.maximum(dz[:, 1:], z[:, 1:] - z[:, :-1])
        dz[:, :-1] = np.maximum(dz[:, :-1], z[:, :-1] - z[:, 1:])
        dz[1:, :] = np.maximum(dz[1:, :], z[1:, :] - z[:-1, :])
        dz[:-1, :] = np.maximum(dz[:-1, :], z[:-1, :] - z[1:, :])
        bad |= (dz > 0.04 + 0.03 * z) & (rng.random(z.shape) < 0.6)
        # glass lets the IR through: mostly invalid
        bad |= glass.reshape(H, W) & (rng.random(z.shape) < 0.7)
        # random blob dropouts (upsampled coarse noise), about 1-2 % of pixels
        off = rng.integers(0, 1 << 20, 3)
        blob = vnoise_exact(self._px + off[0], self._py + off[1], np.int64(off[2]))
        bad |= blob > 0.93
        bad |= rng.random(z.shape) < 0.003
        d = np.round(d * 1000.0) / 1000.0
        bad |= (d < MIN_RANGE_M) | (d > MAX_RANGE_M)
        d[bad] = 0.0
        return d.astype(np.float32)


def _accepts_nthreads(o3d) -> bool:
    try:
        o3d.t.geometry.RaycastingScene(nthreads=1)
        return True
    except TypeError:
        return False

