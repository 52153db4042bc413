"""The allocator thresholds: once a process keeps freed memory, a map integration stops page-faulting on its
per-frame temporaries (what every node process and ``scim`` command sets at start-up)."""

from __future__ import annotations

import subprocess
import sys

import pytest

SCRIPT = r"""
import resource
import numpy as np
from scim_ros.allocator import keep_freed_memory
from scim_ros.mapping.semantic_map import SemanticMap

K = np.array([[525.0, 0, 319.5], [0, 525.0, 239.5], [0, 0, 1]])
yy, xx = np.mgrid[0:480, 0:640]
# slanted walls at three distances: the frames touch different numbers of voxels, so their temporaries
# differ in size from frame to frame, as a moving camera's do
depths = [(d + 0.5 * xx / 640 + 0.3 * yy / 480).astype(np.float32) for d in (1.0, 1.7, 2.6)]
labels = (1 + (xx // 80 + yy // 80) % 10).astype(np.uint16)
unc = (xx / 640.0).astype(np.float32)
color = np.stack([xx % 256, yy % 256, (xx + yy) % 256], -1).astype(np.uint8)
pose = np.eye(4)
m = SemanticMap(voxel_size=0.03, torch_threads=1, o3d_threads=1)

def faults_per_frame(n=12):
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for i in range(n):
        m.integrate(depths[i % 3], K, pose, labels, unc, color)
    return (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / n

faults_per_frame(6)          # the map's blocks are allocated here
before = faults_per_frame()
ok = keep_freed_memory()
faults_per_frame(6)
after = faults_per_frame()
print(ok, keep_freed_memory(), before, after)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the thresholds are glibc's (Linux)")
def test_keeping_freed_memory_ends_the_page_faults_of_map_integration() -> None:
    out = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True, timeout=300, check=True)
    ok, again, before, after = out.stdout.split()
    if ok != "True":
        pytest.skip("this C library has no glibc mallopt")
    assert again == "True"   # set once: later calls give the first result
    # a 640x480 frame's temporaries are a few MB (about 1,000 pages when each comes back zero-filled)
    assert float(after) < 50, (before, after)
