"""Data in and out: ScanNet-layout scene folders and ``.sens`` files (``scene``), rosbag2 reading and writing
(``bag``), the one numpy <-> ROS message conversion (``conversions``), NYU40 class ids (``classes``) and atomic
file writes (``atomic``). The lowest layer: it imports no other step of the method."""
