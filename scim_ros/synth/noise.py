"""Deterministic 2-D noise for procedural textures and sensor dropouts: an integer lattice hash, smooth
value noise, and fast table-lookup versions of value noise and fractal noise.

Everything is pure integer/float32 arithmetic on numpy arrays, seeded per part or per frame, so the
same inputs give the same bits on every machine and the generated scenes are reproducible.
"""

from __future__ import annotations

import numpy as np


def lattice_hash(ix: np.ndarray, iy: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Integer lattice hash -> float32 in [0, 1) (wrapping uint32 arithmetic, deterministic)."""
    h = (ix.astype(np.uint32) * np.uint32(0x27D4EB2D)) ^ (iy.astype(np.uint32) * np.uint32(0x165667B1))
    h = h ^ (np.asarray(seed).astype(np.uint32) * np.uint32(0x9E3779B1))
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x85EBCA77)
    h ^= h >> np.uint32(13)
    h *= np.uint32(0xC2B2AE3D)
    h ^= h >> np.uint32(16)
    return (h >> np.uint32(8)).astype(np.float32) * np.float32(1.0 / (1 << 24))


def vnoise_exact(x: np.ndarray, y: np.ndarray, seed: np.ndarray, period: int = 0) -> np.ndarray:
    """Smooth value noise in [0, 1) on an integer lattice (periodic with ``period`` cells if > 0)."""
    fx, fy = np.floor(x), np.floor(y)
    tx, ty = (x - fx).astype(np.float32), (y - fy).astype(np.float32)
    tx = tx * tx * (3 - 2 * tx)
    ty = ty * ty * (3 - 2 * ty)
    ix, iy = fx.astype(np.int64), fy.astype(np.int64)
    ix1, iy1 = ix + 1, iy + 1
    if period:
        ix, iy, ix1, iy1 = ix % period, iy % period, ix1 % period, iy1 % period
    a, b2 = lattice_hash(ix, iy, seed), lattice_hash(ix1, iy, seed)
    c, d = lattice_hash(ix, iy1, seed), lattice_hash(ix1, iy1, seed)
    return (a + (b2 - a) * tx) * (1 - ty) + (c + (d - c) * tx) * ty


# Noise is looked up in precomputed periodic tables (TEX texels per lattice cell, PERIOD cells):
# one gather per call instead of four hashes, which makes texturing several times cheaper.
_TEX, _PERIOD = 32, 32
_SIZE = _TEX * _PERIOD
_TABLES: dict[int, np.ndarray] = {}


def _noise_table(octaves: int) -> np.ndarray:
    if octaves not in _TABLES:
        g = ((np.arange(_SIZE, dtype=np.float32) + 0.5) / _TEX).astype(np.float32)
        x, y = np.meshgrid(g, g)
        layers = [vnoise_exact(x * 2**o, y * 2**o, np.int64(12345 + 7919 * o), _PERIOD * 2**o) for o in range(3)]
        for n in (1, 2, 3):
            amps = [0.5**o for o in range(n)]
            _TABLES[n] = (sum(a * lay for a, lay in zip(amps, layers)) / np.float32(sum(amps))).astype(np.float32).ravel()
    return _TABLES[octaves]


def _lookup(x: np.ndarray, y: np.ndarray, seed: np.ndarray, octaves: int) -> np.ndarray:
    s = np.asarray(seed, np.int64)
    ox = (s * 0x9E3779B1 >> 7) & (_SIZE - 1)
    oy = (s * 0x85EBCA77 >> 11) & (_SIZE - 1)
    ix = (np.floor(x * np.float32(_TEX)).astype(np.int64) + ox) & (_SIZE - 1)
    iy = (np.floor(y * np.float32(_TEX)).astype(np.int64) + oy) & (_SIZE - 1)
    return _noise_table(octaves)[iy * _SIZE + ix]


def vnoise(x: np.ndarray, y: np.ndarray, seed: np.ndarray) -> np.ndarray:
    """Smooth value noise in [0, 1), about one cycle per unit (seeded, table lookup)."""
    return _lookup(x, y, seed, 1)


def fbm(x: np.ndarray, y: np.ndarray, seed: np.ndarray, octaves: int = 3) -> np.ndarray:
    """Fractal (octave-summed) value noise in [0, 1), seeded, table lookup."""
    return _lookup(x, y, seed, octaves)

