"""Launcher: one process per node, prefixed output, failure and Ctrl-C handling; the ros2 launch file."""

from __future__ import annotations

import ast
import importlib.util
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from scim_ros.ros import launcher

REPO = Path(__file__).resolve().parents[2]

# A stand-in node: prints, then exits with a code, or waits until SIGINT and writes a marker file.
FAKE = f"#!{sys.executable}\n" + textwrap.dedent("""
    import os, signal, sys, time
    name, mode, arg = sys.argv[1], sys.argv[2], sys.argv[3]
    assert "--ros-args" in sys.argv and f"__node:={name}" in sys.argv, sys.argv
    print(f"hello from {name} domain={os.environ['ROS_DOMAIN_ID']} "
          f"range={os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE']} "
          f"profile={os.path.basename(os.environ.get('FASTRTPS_DEFAULT_PROFILES_FILE', '-'))}", flush=True)
    if mode == "exit":
        time.sleep(float(os.environ.get("DELAY", "0")))
        sys.exit(int(arg))
    stopped = []
    def on_sig(s, f):
        open(arg, "w").write(signal.Signals(s).name)
        sys.exit(0)
    signal.signal(signal.SIGINT, on_sig if mode == "wait" else signal.SIG_IGN)
    signal.signal(signal.SIGTERM, on_sig)
    while True:
        time.sleep(0.05)
""")


def _config(tmp: Path, nodes: list[dict], **launch: object) -> Path:
    script = tmp / "fake.py"
    script.write_text(FAKE)
    script.chmod(0o755)
    for n in nodes:
        n.setdefault("executable", str(script))
    cfg = tmp / "launch.yaml"
    cfg.write_text(yaml.safe_dump({"launch": {"grace_period_s": 1.0, "check_domain_s": 0, **launch}, "nodes": nodes}))
    return cfg


def _run(cfg: Path, *extra: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "scim_ros.cli.main", "launch", str(cfg), *extra], capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.slow
def test_two_nodes_prefixed_and_end_node(tmp_path: Path) -> None:
    cfg = _config(tmp_path, [
        {"name": "alpha", "arguments": ["alpha", "wait", str(tmp_path / "alpha.stop")]},
        {"name": "b", "arguments": ["b", "exit", "0"], "end": True, "env": {"DELAY": "1.0"}},
    ], domain_id=77, transport="shm")
    res = _run(cfg)
    assert res.returncode == 0, res.stdout + res.stderr
    out = res.stdout
    # SHM only: the nodes get SYSTEM_DEFAULT, which leaves the profile's socket-free transport in force
    assert "[alpha ] hello from alpha domain=77 range=SYSTEM_DEFAULT profile=fastdds_shm.xml" in out
    assert "to see the graph from another shell: export ROS_DOMAIN_ID=77 ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT" in out
    assert "[b     ] hello from b domain=77" in out
    assert "b finished: end of the launch" in out
    assert (tmp_path / "alpha.stop").read_text() == "SIGINT"  # the other node was stopped with SIGINT


@pytest.mark.slow
def test_failing_node_stops_the_others(tmp_path: Path) -> None:
    cfg = _config(tmp_path, [
        {"name": "survivor", "arguments": ["survivor", "wait", str(tmp_path / "s.stop")]},
        {"name": "optional", "arguments": ["optional", "exit", "5"], "required": False},
        {"name": "crash", "arguments": ["crash", "exit", "3"], "env": {"DELAY": "1.0"}},
    ], transport="default")
    t0 = time.monotonic()
    res = _run(cfg)
    assert res.returncode == 1
    assert "optional exited with 5 (not required)" in res.stdout
    assert "crash failed (exit 3): stopping all nodes" in res.stdout
    assert "profile=-" in res.stdout  # default transport: no SHM profile
    assert (tmp_path / "s.stop").read_text() == "SIGINT"
    assert time.monotonic() - t0 < 20


@pytest.mark.slow
def test_sigint_stops_all_and_escalates(tmp_path: Path) -> None:
    cfg = _config(tmp_path, [
        {"name": "n1", "arguments": ["n1", "wait", str(tmp_path / "n1.stop")]},
        {"name": "stubborn", "arguments": ["stubborn", "ignore-sigint", str(tmp_path / "n2.stop")]},
    ])
    p = subprocess.Popen([sys.executable, "-m", "scim_ros.cli.main", "launch", str(cfg)], stdout=subprocess.PIPE,
                         stderr=subprocess.STDOUT, text=True)
    seen = []
    while sum("hello from" in s for s in seen) < 2:
        line = p.stdout.readline()
        assert line, "".join(seen)
        seen.append(line)
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=30)
    assert p.returncode == 130
    assert (tmp_path / "n1.stop").read_text() == "SIGINT"
    assert (tmp_path / "n2.stop").read_text() == "SIGTERM"  # ignored SIGINT, stopped by the escalation
    assert "escalating" in out


@pytest.mark.slow
def test_config_errors_and_overrides(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("nodes:\n  - name: x\n")
    with pytest.raises(launcher.LaunchError, match="module"):
        launcher.load_config(bad)
    bad.write_text("nodes:\n  - {name: x, module: m, parameters: [missing.yaml]}\n")
    with pytest.raises(launcher.LaunchError, match="missing.yaml"):
        launcher.load_config(bad)
    bad.write_text("nodes:\n  - {name: x, module: m}\n  - {name: x, module: m}\n")
    with pytest.raises(launcher.LaunchError, match="unique"):
        launcher.load_config(bad)
    cfg = launcher.load_config(REPO / "scim_ros" / "config" / "graph_online.yaml", ["player.bag=bags/x", "player.rate=2.0"])
    player = next(n for n in cfg.nodes if n.name == "player")
    assert player.params[-1] == {"bag": "bags/x", "rate": 2.0}
    cmd = launcher.node_command(player, tmp_path)
    assert cmd[1:3] == ["-m", "scim_ros.ros.nodes.player_node"] and "__node:=player" in cmd
    with pytest.raises(launcher.LaunchError, match="unknown nodes"):
        launcher.load_config(REPO / "scim_ros" / "config" / "graph_online.yaml", ["nobody.x=1"])
    assert _run(bad).returncode == 2


@pytest.mark.parametrize("graph", ["graph_online.yaml", "graph_demo.yaml"])
def test_shipped_graphs_record_what_the_trainer_reads(graph: str) -> None:
    """The README trains on either graph's recording: it must hold the colour frames, the pseudo-labels and
    their class table on the topics `scim train` reads by default."""
    from scim_ros.adaptation import training

    cfg = launcher.load_config(REPO / "scim_ros" / "config" / graph, ["player.bag=bags/x"])
    rec = next(n for n in cfg.nodes if n.name == "recorder")
    topics = {t.split(":")[0] for prm in rec.params if isinstance(prm, dict) for t in prm.get("topics", [])}
    assert {training.COLOR_TOPIC, training.LABEL_TOPIC, training.CLASSES_TOPIC} <= topics, topics


def _load_launch_file():
    spec = importlib.util.spec_from_file_location("scim_launch_file", REPO / "launch" / "scim.launch.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_ros2_launch_file_matches_yaml() -> None:
    src = (REPO / "launch" / "scim.launch.py").read_text()
    tree = ast.parse(src)
    assert any(isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description" for n in tree.body)
    mod = _load_launch_file()  # imports without ros2 launch installed
    path = REPO / "scim_ros" / "config" / "graph_online.yaml"
    specs = mod.node_specs(path)
    cfg = launcher.load_config(path)
    enabled = [n for n in cfg.nodes if n.enabled]
    assert [s["name"] for s in specs] == [n.name for n in enabled]
    for s, n in zip(specs, enabled):
        assert n.cmd_prefix[-1].endswith(s["executable"])  # scim_ros.ros.nodes.player_node -> player_node
        files = [p for p in s["parameters"] if isinstance(p, str)]
        assert files == [str(p) for p in n.params if isinstance(p, Path)]
        assert all(Path(f).exists() for f in files)
        assert s["end"] == n.end and s["required"] == n.required
    setup = (REPO / "setup.py").read_text()
    for s in specs:  # console scripts that ros2 launch will run exist in setup.py
        assert f'"{s["executable"].removesuffix("_node")}"' in setup


@pytest.mark.ros
@pytest.mark.slow
def test_launch_player_and_recorder_over_shm(tmp_path: Path) -> None:
    """The real graph pieces under the launcher with the shared-memory transport profile."""
    from scim_ros.data import bag
    from scim_ros.data.scene import Frame

    class S:
        name, skipped_invalid_pose = "l", 0

        def frames(self):
            rng = np.random.default_rng(0)
            for i in range(30):
                yield Frame(index=i, stamp_ns=i * 33_333_333, color=rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
                            depth=np.ones((48, 64), np.float32), pose=np.eye(4),
                            K=np.array([[40.0, 0, 32], [0, 40.0, 24], [0, 0, 1]]))

    bag.convert_scene(S(), tmp_path / "in")
    cfg = tmp_path / "g.yaml"
    cfg.write_text(yaml.safe_dump({
        "launch": {"transport": "shm", "grace_period_s": 3.0},
        "nodes": [
            {"name": "player", "module": "scim_ros.ros.nodes.player_node",
             "parameters": [{"bag": str(tmp_path / "in"), "mode": "realtime", "rate": 2.0,
                                            "done_linger_s": 0.5}]},
            {"name": "recorder", "module": "scim_ros.ros.nodes.recorder_node", "end": True,
             "parameters": [{"bag": str(tmp_path / "out"), "stop_delay_s": 0.5,
                                              "topics": ["/camera/color/image_raw:sensor_msgs/msg/Image"]}]},
        ]}))
    res = _run(cfg, "-p", f"recorder.force={'true'}", timeout=90)
    assert res.returncode == 0, res.stdout + res.stderr
    assert "[recorder]" in res.stdout and "[player  ]" in res.stdout
    assert bag.bag_info(tmp_path / "out").topics["/camera/color/image_raw"][1] == 30


def test_multi_node_process_is_not_renamed_and_params_are_keyed(tmp_path: Path) -> None:
    """The mapper process runs three rclpy nodes: no __node remap, overrides keyed by each node's name."""
    cfg = launcher.load_config(REPO / "scim_ros" / "config" / "graph_online.yaml",
                               ["mapping.voxel_size=0.05", "discovery.n_calls=7", "player.bag=bags/x"])
    mapper = next(n for n in cfg.nodes if n.name == "mapper")
    assert mapper.ros_nodes == ["mapping", "rendering", "discovery"]
    cmd = launcher.node_command(mapper, tmp_path)
    assert not any(a.startswith("__node:=") for a in cmd)
    files = [Path(cmd[i + 1]) for i, a in enumerate(cmd) if a == "--params-file" and str(cmd[i + 1]).startswith(str(tmp_path))]
    docs = [yaml.safe_load(f.read_text()) for f in files]
    assert {"mapping": {"ros__parameters": {"voxel_size": 0.05}}} in docs
    assert {"discovery": {"ros__parameters": {"n_calls": 7}}} in docs
    player = next(n for n in cfg.nodes if n.name == "player")
    assert "__node:=player" in launcher.node_command(player, tmp_path)
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"nodes": [{"name": "m", "module": "x", "ros_nodes": ["a"],
                                              "parameters": [{"voxel_size": 1}]}]}))
    with pytest.raises(launcher.LaunchError, match="keyed by its ros_nodes"):
        launcher.load_config(bad)


def test_graph_env_defaults_keep_user_settings(tmp_path: Path) -> None:
    cfg = launcher.load_config(_config(tmp_path, [{"name": "a", "arguments": ["a", "exit", "0"]}], domain_id=5, transport="default"))
    env = launcher.graph_env(cfg, base={"PATH": "/usr/bin"})
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST" and env["ROS_DOMAIN_ID"] == "5"
    assert env["OMP_WAIT_POLICY"] == "PASSIVE"  # spinning OpenMP threads starve the other node processes
    assert "FASTRTPS_DEFAULT_PROFILES_FILE" not in env
    env = launcher.graph_env(cfg, base={"OMP_WAIT_POLICY": "ACTIVE"})
    assert env["OMP_WAIT_POLICY"] == "ACTIVE"


@pytest.mark.ros
@pytest.mark.slow
def test_a_second_graph_on_the_same_domain_is_refused(tmp_path: Path) -> None:
    """Nodes of the same names already on the domain: the launch stops before starting anything, naming them."""
    cfg_path = _config(tmp_path, [{"name": "player", "arguments": ["player", "wait", str(tmp_path / "p.stop")]}],
                       check_domain_s=2.0, domain_id=150 + int(time.time()) % 40)
    cfg = launcher.load_config(cfg_path)
    env = launcher.graph_env(cfg)
    other = subprocess.Popen([sys.executable, "-c", textwrap.dedent("""
        import rclpy, sys
        rclpy.init()
        node = rclpy.create_node("player")
        print("up", flush=True)
        try:
            rclpy.spin(node)
        except BaseException:
            pass
    """)], env=env, stdout=subprocess.PIPE, text=True)
    try:
        assert other.stdout.readline().strip() == "up"
        res = _run(cfg_path)
        assert res.returncode == 2, res.stdout + res.stderr
        assert f"domain {env['ROS_DOMAIN_ID']} already runs nodes named ['player']" in res.stderr
        assert not (tmp_path / "p.stop").exists() and "hello from player" not in res.stdout   # nothing started
    finally:
        other.send_signal(signal.SIGINT)
        other.wait(timeout=20)
