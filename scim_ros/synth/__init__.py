"""Synthetic indoor RGB-D scenes with ground truth, written as ScanNet export folders.

Why: the project has no labelled real data, yet every stage (segmentation, mapping, clustering,
evaluation) needs scenes with exact per-pixel NYU40 labels, instances, depth and poses, plus
*novel* objects (television 25, books 23, towel 27) that the base model never trains on.

A room is built from boxes and prisms (walls, floor, ceiling, doors, windows, furniture ...) and
ray-cast; each hit maps to a part with a class, an instance and a procedural material, and the sensor
model adds shading, exposure drift, colour noise and Kinect-like depth noise and holes. Each scene
``synth_<seed>`` has two camera trajectories in the same room, ``_00`` (training, an orbit) and ``_01``
(a new path); the same arguments give byte-identical files.

Modules, in the order a scene is made:

- :mod:`~scim_ros.synth.room`: the room model (:class:`Part`, :class:`Room`) and part meshes.
- :mod:`~scim_ros.synth.layout`: placement bookkeeping (free wall slots, floor footprints, camera targets).
- :mod:`~scim_ros.synth.furniture`: one builder per kind of object and ``build_room`` for a seed.
- :mod:`~scim_ros.synth.noise`: deterministic lattice hash, value noise and fractal noise.
- :mod:`~scim_ros.synth.materials`: procedural albedo of each material (wood, tiles, fabric, screens, ...).
- :mod:`~scim_ros.synth.render`: the Open3D ray caster and sensor model (``Renderer``, ``intrinsics``).
- :mod:`~scim_ros.synth.trajectory`: smooth camera paths through free space (``make_trajectory``).
- :mod:`~scim_ros.synth.generator`: ``generate_scene``, which renders and writes the trajectory folders.
- :mod:`~scim_ros.synth.cache`: ``cached_scene``, the on-disk cache of generated scenes, and ``cache_root``.
"""
