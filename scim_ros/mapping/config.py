"""The map's settings, declared once: the mapping node's parameters, ``scim discover``'s options and
``SemanticMap``'s defaults all come from :class:`MapConfig`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from scim_ros.settings import setting


@dataclass
class MapConfig:
    """The semantic TSDF map (paper step 2) and how it is rendered (step 3)."""

    voxel_size: float = setting(0.03, "voxel edge in metres (paper: 3 cm)")
    trunc_voxels: float = setting(3.0, "TSDF truncation in voxels")
    depth_min: float = setting(0.1, "closest valid depth in metres")
    depth_max: float = setting(5.0, "farthest integrated depth in metres")
    block_resolution: int = setting(8, "voxels per block edge (4, 8 or 16)")
    block_count: int = setting(50000, "most voxel blocks (bounds memory; a frame needing more is dropped as "
                                      "map_full)")
    num_classes: int = setting(40, "class-count slots per voxel; label ids above it do not vote (counted)")
    map_device: str = setting("CPU:0", "device of the map ('CPU:0', 'CUDA:0'; torch's 'cpu', 'cuda' too)")
    clear_radius: float = setting(0.0, "drop blocks farther than this (m) from the camera before each frame; "
                                       "0 = never")
    threads: int = setting(2, "Open3D / torch threads of the map (0 = library default)")
    render_method: str = setting("mesh", "how renders find the surface: 'mesh' (marching cubes once per map "
                                         "state + Embree, faster and sub-voxel accurate) or 'raycast' (open3d's "
                                         "TSDF ray caster)")

    def map_kwargs(self) -> dict[str, Any]:
        """``SemanticMap`` constructor arguments."""
        threads = int(self.threads) or None
        return dict(voxel_size=float(self.voxel_size), trunc_voxels=float(self.trunc_voxels),
                    depth_min=float(self.depth_min), depth_max=float(self.depth_max),
                    block_resolution=int(self.block_resolution), block_count=int(self.block_count),
                    num_classes=int(self.num_classes), device=str(self.map_device),
                    clear_radius=float(self.clear_radius) or None, o3d_threads=threads, torch_threads=threads,
                    render_method=str(self.render_method))


DEFAULTS = MapConfig()
