"""The default launch keeps the graph off the network: no socket of its processes on a non-loopback address."""

from __future__ import annotations

import ipaddress
import os
import re
import shutil
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import yaml

pytest.importorskip("rclpy")

# two real rclpy nodes: a publisher and a subscriber that writes how many messages it received
NODE = f"#!{sys.executable}\n" + textwrap.dedent("""
    import sys, time, rclpy
    from std_msgs.msg import String
    role, out = sys.argv[1], sys.argv[2]
    rclpy.init(args=sys.argv)
    node = rclpy.create_node("net_" + role)
    got = []
    if role == "pub":
        pub = node.create_publisher(String, "/net_check", 10)
    else:
        node.create_subscription(String, "/net_check", lambda m: got.append(m.data), 10)
    t = time.time()
    while time.time() - t < 8:
        if role == "pub":
            pub.publish(String(data="x"))
        rclpy.spin_once(node, timeout_sec=0.1)
    if role == "sub":
        open(out, "w").write(str(len(got)))
""")


def _descendants(pid: int) -> set[int]:
    out = subprocess.run(["ps", "-e", "-o", "pid=,ppid="], capture_output=True, text=True).stdout
    children: dict[int, list[int]] = {}
    for line in out.splitlines():
        p, pp = (int(v) for v in line.split())
        children.setdefault(pp, []).append(p)
    seen, todo = set(), [pid]
    while todo:
        p = todo.pop()
        seen.add(p)
        todo += children.get(p, [])
    return seen


def _bound(pids: set[int]) -> set[str]:
    """Local addresses of the TCP / UDP sockets the processes hold (from ``ss -tulpn``)."""
    out = subprocess.run(["ss", "-H", "-tulpn"], capture_output=True, text=True).stdout
    addrs = set()
    for line in out.splitlines():
        owners = {int(m) for m in re.findall(r"pid=(\d+)", line)}
        if owners & pids:
            addrs.add(line.split()[4].rsplit(":", 1)[0].strip("[]"))
    return addrs


def _launch_and_watch(tmp: Path, transport: str) -> tuple[set[str], int]:
    script = tmp / "node.py"
    script.write_text(NODE)
    script.chmod(0o755)
    count = tmp / f"received_{transport}"
    nodes = [{"name": "pub", "executable": str(script), "arguments": ["pub", "-"]},
             {"name": "sub", "executable": str(script), "arguments": ["sub", str(count)], "end": True}]
    cfg = tmp / f"launch_{transport}.yaml"
    cfg.write_text(yaml.safe_dump({"launch": {"grace_period_s": 2.0, "transport": transport}, "nodes": nodes}))
    env = {k: v for k, v in os.environ.items() if k != "ROS_AUTOMATIC_DISCOVERY_RANGE"}
    env["ROS_DOMAIN_ID"] = str(150 + os.getpid() % 50)
    proc = subprocess.Popen([sys.executable, "-m", "scim_ros.cli.main", "launch", str(cfg)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen: set[str] = set()
    t = time.time()
    while proc.poll() is None and time.time() - t < 40:
        seen |= _bound(_descendants(proc.pid) - {proc.pid})
        time.sleep(0.5)
    out = proc.communicate(timeout=30)[0]
    assert proc.returncode == 0, out
    return seen, int(count.read_text())


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("ss") is None, reason="ss (iproute2) is not installed")
def test_default_launch_binds_no_network_address(tmp_path: Path) -> None:
    """The default transport (SHM only) opens no socket at all, yet the nodes talk; the check itself sees
    the sockets of the multi-host transport, which binds every interface."""
    addrs, received = _launch_and_watch(tmp_path, "shm")
    assert received > 0
    open_to_network = {a for a in addrs if a == "*" or not ipaddress.ip_address(a.split("%")[0]).is_loopback}
    assert not open_to_network, f"the default launch's nodes bind {sorted(open_to_network)}"
    addrs, received = _launch_and_watch(tmp_path, "default")
    assert received > 0 and addrs, "with --transport default the nodes use UDP: the check must see its sockets"
