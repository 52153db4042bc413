"""The default launch keeps the graph off the network: no socket of its processes on a non-loopback address."""

from __future__ import annotations

import ipaddress
import json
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


# a participant of the same domain that only uses another interface (UDP on a non-loopback address, the wider
# discovery range): which nodes it discovers and how many /net_check messages it receives in 8 s
STRANGER = f"#!{sys.executable}\n" + textwrap.dedent("""
    import json, sys, time, rclpy
    from std_msgs.msg import String
    rclpy.init(args=sys.argv)
    node = rclpy.create_node("stranger")
    got = []
    node.create_subscription(String, "/net_check", lambda m: got.append(m.data), 10)
    seen = set()
    t = time.time()
    while time.time() - t < 8:
        rclpy.spin_once(node, timeout_sec=0.1)
        seen |= set(node.get_node_names())
    open(sys.argv[1], "w").write(json.dumps({"nodes": sorted(seen), "received": len(got)}))
""")

STRANGER_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>other_interface</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList><address>{address}</address></interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="stranger" is_default_profile="true">
    <rtps>
      <userTransports><transport_id>other_interface</transport_id></userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
"""


def _other_interface_address() -> str | None:
    """An IPv4 address of this host that is not loopback (None when there is none or ``ip`` is missing)."""
    if shutil.which("ip") is None:
        return None
    out = subprocess.run(["ip", "-o", "-4", "addr", "show", "scope", "global"], capture_output=True,
                         text=True).stdout
    for m in re.finditer(r"inet (\d+\.\d+\.\d+\.\d+)/", out):
        return m.group(1)
    return None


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


def _launch_and_watch(tmp: Path, transport: str,
                      stranger: str | None = None) -> tuple[set[str], int, dict | None]:
    """Launch a publisher and a subscriber node with ``transport``; the addresses their processes bound, what
    the subscriber received, and (with ``stranger``, an address) what a participant on that interface saw."""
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
    other = None
    if stranger is not None:
        (tmp / "stranger.py").write_text(STRANGER)
        (tmp / "stranger.xml").write_text(STRANGER_PROFILE.format(address=stranger))
        senv = {**env, "ROS_AUTOMATIC_DISCOVERY_RANGE": "SUBNET",
                "FASTDDS_DEFAULT_PROFILES_FILE": str(tmp / "stranger.xml")}
        senv.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
        other = subprocess.Popen([sys.executable, str(tmp / "stranger.py"), str(tmp / f"stranger_{transport}.json")],
                                 env=senv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen: set[str] = set()
    t = time.time()
    while proc.poll() is None and time.time() - t < 40:
        seen |= _bound(_descendants(proc.pid) - {proc.pid})
        time.sleep(0.5)
    out = proc.communicate(timeout=30)[0]
    assert proc.returncode == 0, out
    saw = None
    if other is not None:
        sout = other.communicate(timeout=30)[0]
        assert other.returncode == 0, sout
        saw = json.loads((tmp / f"stranger_{transport}.json").read_text())
    return seen, int(count.read_text()), saw


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("ss") is None, reason="ss (iproute2) is not installed")
def test_default_launch_binds_no_network_address(tmp_path: Path) -> None:
    """The default transport (SHM only) opens no socket at all, yet the nodes talk; the check itself sees
    the sockets of the multi-host transport, which binds every interface."""
    addrs, received, _ = _launch_and_watch(tmp_path, "shm")
    assert received > 0
    open_to_network = {a for a in addrs if a == "*" or not ipaddress.ip_address(a.split("%")[0]).is_loopback}
    assert not open_to_network, f"the default launch's nodes bind {sorted(open_to_network)}"
    addrs, received, _ = _launch_and_watch(tmp_path, "default")
    assert received > 0 and addrs, "with --transport default the nodes use UDP: the check must see its sockets"


@pytest.mark.slow
def test_a_participant_on_another_interface_finds_nothing_of_the_default_graph(tmp_path: Path) -> None:
    """A participant of the same domain on a non-loopback interface, with the wider discovery range, discovers
    no node of the default launch and receives none of its messages; the same participant finds and hears the
    nodes of a launch with ``transport: default`` (the documented multi-host choice), so it can see a graph
    that is open to the network."""
    address = _other_interface_address()
    if address is None:
        pytest.skip("this host has no non-loopback IPv4 address (or no `ip`) for the other participant")
    _, received, saw = _launch_and_watch(tmp_path, "shm", stranger=address)
    assert received > 0 and saw is not None
    assert set(saw["nodes"]) == {"stranger"} and saw["received"] == 0, saw      # nothing but itself
    _, received, saw = _launch_and_watch(tmp_path, "default", stranger=address)
    assert received > 0 and saw is not None
    assert {"pub", "sub"} <= set(saw["nodes"]) and saw["received"] > 0, saw    # the launcher names them
