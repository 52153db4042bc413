"""Paper steps 2 and 3, mapping and rendering: the TSDF volume (``volume``) that frames are fused into
(``integration``) with per-voxel class counts and mean uncertainty (``semantics``), behind the ``SemanticMap``
facade (``semantic_map``); its surface (``surface``), files (``persistence``, ``ply``) and input checks
(``inputs``); and rendering the map back into camera poses (``rendering`` with ``mesh_cast``, ``raycast``,
``pixel_voxels``)."""
