"""The time base of scenes and bags: every frame carries a real, non-zero time.

ROS reads time 0 as "unset" (tf2 takes it as "latest", sim time as "no clock yet"), so a scene without
absolute timestamps starts at :data:`EPOCH_NS` (2023-11-14T22:13:20Z) and frame ``i`` follows at
``i / STAMP_HZ``; stamps before :data:`ABSOLUTE_FROM_NS` (2001-09-09) are read as relative to the start of the
recording and moved to :data:`EPOCH_NS`. Absolute stamps (a robot's, or ``.sens`` timestamps that are) stay.
"""

from __future__ import annotations

STAMP_HZ = 30.0
EPOCH_NS = 1_700_000_000 * 10**9
ABSOLUTE_FROM_NS = 10**18


def absolute_stamp(stamp_ns: int) -> int:
    """A frame's time in the bag: absolute stamps as they are, relative ones (and 0) from :data:`EPOCH_NS`."""
    stamp_ns = int(stamp_ns)
    return stamp_ns if stamp_ns >= ABSOLUTE_FROM_NS else EPOCH_NS + stamp_ns


def index_stamp(index: int) -> int:
    """The time of frame ``index`` of a scene without timestamps."""
    return EPOCH_NS + int(round(index * 1e9 / STAMP_HZ))
