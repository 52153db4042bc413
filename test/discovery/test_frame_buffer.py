"""The frames the mapper keeps for discovery: bounded in frames and bytes, thinned evenly, counted."""

from __future__ import annotations

import collections

import numpy as np
import pytest

from scim_ros.discovery.frame_buffer import FrameBuffer


def _buffer(**kw: object) -> tuple[FrameBuffer, collections.Counter]:
    drops: collections.Counter = collections.Counter()
    return FrameBuffer(on_drop=lambda reason: drops.update([reason]), **kw), drops


def test_a_long_640x480_trajectory_stays_within_the_byte_budget_and_covers_the_whole_room() -> None:
    """5,000 frames of 640x480 colour, labels and features (3.3 MiB each, 16 GiB in all) through the default
    1 GiB budget: the kept frames stay within it, are spread evenly from the first frame to the last, and every
    frame that went is counted."""
    color = np.zeros((480, 640, 3), np.uint8)
    labels = np.zeros((480, 640), np.uint16)
    features = np.zeros((96, 60, 80), np.float32)
    per_frame = color.nbytes + labels.nbytes + features.nbytes
    budget = 1024 * 2**20
    buf, drops = _buffer(max_frames=5000, max_bytes=budget)
    peak = 0
    for s in range(5000):
        stamp = 1_000_000 + s * 33_000_000
        buf.put(stamp, color=color, frame_id="cam")   # the parts come one message at a time
        buf.put(stamp, labels=labels)
        buf.put(stamp, features=features)
        peak = max(peak, buf.nbytes)
    kept = buf.stamps()
    assert peak <= budget and buf.nbytes == len(kept) * per_frame
    assert len(kept) > budget // per_frame // 2               # at least half the budget in use
    positions = [(k - 1_000_000) // 33_000_000 for k in kept]
    assert positions[0] == 0 and positions[-1] >= 5000 - buf.stride   # the first and the last stretch
    assert set(np.diff(positions)) == {buf.stride}                     # evenly spaced
    assert drops["frame_buffer_thinned"] + drops["frame_buffer_skipped"] == 5000 - len(kept)
    assert all(buf.get(k).features is not None and buf.get(k).color is not None for k in kept)


def test_frame_count_bound_thins_too_and_late_parts_of_dropped_frames_are_not_kept() -> None:
    buf, drops = _buffer(max_frames=4)
    for s in range(10):
        buf.put(s, color=np.zeros(4, np.uint8))
    assert buf.stamps() == [0, 4, 8] and buf.stride == 4
    assert drops["frame_buffer_thinned"] == 4 and drops["frame_buffer_skipped"] == 3
    assert not buf.put(5, labels=np.zeros(4, np.uint16))      # a late part of a frame that went
    assert buf.get(5) is None and not buf.expects(5)
    assert buf.expects(8) and buf.expects(12345)              # kept, and not seen yet
    assert buf.put(8, labels=np.zeros(4, np.uint16)) and buf.get(8).labels is not None


def test_growing_a_kept_frame_over_the_budget_thins_and_one_huge_frame_is_not_kept() -> None:
    buf, drops = _buffer(max_frames=100, max_bytes=3000 + 10)
    for s in range(3):
        buf.put(s, color=np.zeros(1000, np.uint8))
    assert len(buf) == 3 and buf.nbytes == 3000
    buf.put(2, labels=np.zeros(500, np.uint16))               # frame 2 grows past the budget
    assert buf.stamps() == [0, 2] and buf.nbytes == 3000 and drops["frame_buffer_thinned"] == 1
    huge, d2 = _buffer(max_frames=10, max_bytes=100)
    assert not huge.put(0, color=np.zeros(1000, np.uint8))
    assert len(huge) == 0 and huge.nbytes == 0 and d2["frame_buffer_thinned"] == 1
    with pytest.raises(ValueError, match="max_frames"):
        FrameBuffer(max_frames=0)
    with pytest.raises(ValueError, match="max_bytes"):
        FrameBuffer(max_frames=1, max_bytes=0)
