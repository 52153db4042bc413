"""``scim launch CONFIG.yaml``: start a node graph as one process per node, without ``ros2 launch``.

A launch config (the same file drives ``launch/scim.launch.py`` under a full ROS install)::

    launch:
      transport: shm          # shm (Fast DDS shared memory only, fastdds_shm.xml) | default
      domain_id: null         # null: keep $ROS_DOMAIN_ID, else pick one for this launch
      discovery_range: LOCALHOST   # with shm the nodes get SYSTEM_DEFAULT: no socket at all (node_discovery_range)
      grace_period_s: 5.0
    nodes:
      - name: player
        module: scim_ros.ros.nodes.player_node      # or  executable: player_node
        parameters: [player.yaml, {bag: bags/x}]   # files (relative to the config) or dicts
        remappings: {/camera/color/image_raw: /cam/image}  # or ["from:=to", ...]
        env: {OMP_NUM_THREADS: "2"}
        required: true        # false: its failure does not stop the graph
        end: false            # true: its clean exit (0) ends the launch
        enabled: true         # false: listed but not started

Each node runs as ``python -m MODULE --ros-args -r __node:=NAME --params-file F ... -r from:=to``; its
output lines are prefixed with ``[NAME]``. Ctrl-C (SIGINT) or SIGTERM stops every node (SIGINT,
then SIGTERM, then SIGKILL after the grace period); so does a required node exiting non-zero, and
the launch then exits non-zero. Every node's exit code is reported. A scim_ros node stops with exit 0
on SIGINT (``runtime.run_node``): a launch stopped by a signal exits 0 when every node did so without
the escalation, else 130 (SIGINT) / 143 (SIGTERM).
"""

from __future__ import annotations

import argparse
import difflib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, TextIO

import yaml

from scim_ros.errors import LaunchError, SettingsError
from scim_ros.ros.settings import NODES, node_settings
from scim_ros.settings import coerce

# the shipped launch configs and transport profile: package data, so a wheel, a colcon install and a source
# checkout find them alike (colcon also installs them to share/scim_ros/config for `ros2 launch`)
CONFIG_DIR = Path(os.fspath(resources.files("scim_ros") / "config"))
SHM_PROFILE = "fastdds_shm.xml"


@dataclass
class NodeSpec:
    name: str
    cmd_prefix: list[str]            # python -m module | executable
    params: list[Path | dict]        # files or dicts, in order
    remappings: list[tuple[str, str]]
    env: dict[str, str]
    required: bool = True
    end: bool = False
    enabled: bool = True
    args: list[str] = field(default_factory=list)
    # rclpy nodes inside this process when it runs several (e.g. the mapper process: mapping, rendering,
    # discovery). Such a process is not renamed (a global __node remap would rename all of them) and its
    # dict parameters are keyed by these node names.
    ros_nodes: list[str] = field(default_factory=list)


@dataclass
class LaunchConfig:
    path: Path
    nodes: list[NodeSpec]
    transport: str = "shm"
    domain_id: int | None = None
    discovery_range: str = "LOCALHOST"
    grace_period_s: float = 5.0
    # look for nodes of the same names on the domain before starting: a second graph there would mix its
    # frames with this one's without an error (seconds of listening; 0 = no check)
    check_domain_s: float = 1.5


def find_file(name: str, base: Path) -> Path:
    """The config lookup: ``name`` as given when absolute, else the first that exists of ``base / name``,
    ``./name`` and the package's config folder (``base / name`` when none does)."""
    p = Path(os.path.expanduser(name))
    if p.is_absolute():
        return p
    for cand in (base / p, Path.cwd() / p, CONFIG_DIR / p):
        if cand.exists():
            return cand.resolve()
    return (base / p).resolve()


def _remaps(raw: Any, where: str) -> list[tuple[str, str]]:
    if raw is None:
        return []
    if isinstance(raw, dict):
        return [(str(k), str(v)) for k, v in raw.items()]
    out = []
    for r in raw:
        if isinstance(r, str) and ":=" in r:
            a, b = r.split(":=", 1)
        elif isinstance(r, (list, tuple)) and len(r) == 2:
            a, b = r
        else:
            raise LaunchError(f"{where}: remapping {r!r} is not 'from:=to' or [from, to]")
        out.append((str(a), str(b)))
    return out


def known_parameters(module: str | None, ros_nodes: list[str]) -> dict[str, set[str]] | None:
    """Parameter names of the rclpy nodes a scim_ros process runs (node name -> names), from their settings
    (:data:`scim_ros.ros.settings.NODES`); None for other packages' executables (nothing to check against)."""
    if not module or not module.startswith("scim_ros.ros.nodes."):
        return None
    names = ros_nodes or [module.rsplit(".", 1)[1].removesuffix("_node")]
    return {n: {s.name for s in node_settings(n)} | {"use_sim_time"} for n in names if n in NODES} or None


def _check_overrides(extra: dict[str, dict[str, Any]], name: str, module: str | None, ros_nodes: list[str]) -> None:
    """``-p`` keys must name a node that reads them: a multi-node process by one of its nodes, and a parameter
    that node declares (a silently ignored override is worse than an error); values are made the setting's type."""
    if ros_nodes and name in extra and name not in ros_nodes:
        raise LaunchError(f"override {name}.{next(iter(extra[name]))}: {name!r} runs several nodes "
                          f"({', '.join(ros_nodes)}): name the one the parameter belongs to")
    known = known_parameters(module, ros_nodes)
    if known is None:
        return
    for node, names in known.items():
        bad = sorted(set(extra.get(node, {})) - names)
        if bad:
            hints = [m for b in bad for m in difflib.get_close_matches(b, names, n=1)]
            raise LaunchError(f"override {node}.{bad[0]}: node {node!r} has no parameter {bad[0]!r}"
                              + (f" (did you mean {hints[0]!r}?)" if hints else "")
                              + f"; its parameters: {', '.join(sorted(names))}")
        # in the setting's type, as rclpy wants it (600 for a float is 600.0); a value of another kind is an
        # error here, before any process starts, instead of a node dying on its parameter type
        declared = {s.name: s for s in node_settings(node)}
        given = extra.get(node, {})
        for key in [k for k in given if k in declared]:
            try:
                value = coerce(declared[key], given[key])
            except SettingsError as exc:
                raise LaunchError(f"override {node}.{key}: {exc}") from None
            given[key] = list(value) if isinstance(value, tuple) else value   # a ROS parameter list


def load_config(path: str | os.PathLike, overrides: list[str] | None = None) -> LaunchConfig:
    """Parse and check a launch config; ``overrides`` are ``NODE.PARAM=VALUE`` (VALUE as YAML)."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise LaunchError(f"launch config {path} cannot be read: {exc}") from exc
    except yaml.YAMLError as exc:
        raise LaunchError(f"launch config {path} is not valid YAML: {exc}") from exc
    if not isinstance(data, dict) or not isinstance(data.get("nodes"), list):
        raise LaunchError(f"launch config {path} needs a 'nodes' list")
    opts = data.get("launch") or {}
    base = path.resolve().parent
    extra: dict[str, dict[str, Any]] = {}
    for ov in overrides or []:
        key, sep, val = ov.partition("=")
        node, dot, param = key.partition(".")
        if not sep or not dot or not node or not param:
            raise LaunchError(f"override {ov!r} is not NODE.PARAM=VALUE")
        extra.setdefault(node, {})[param] = yaml.safe_load(val)
    nodes: list[NodeSpec] = []
    for i, n in enumerate(data["nodes"]):
        where = f"{path} node #{i + 1}"
        if not isinstance(n, dict) or not n.get("name"):
            raise LaunchError(f"{where}: each node needs a 'name'")
        name = str(n["name"])
        where = f"{path} node {name!r}"
        if "module" in n:
            prefix = [sys.executable, "-m", str(n["module"])]
        elif "executable" in n:
            exe = str(n["executable"])
            found = shutil.which(exe)
            if found is None and exe.endswith("_node"):
                prefix = [sys.executable, "-m", f"scim_ros.ros.nodes.{exe}"]  # works without console scripts
            elif found is None:
                raise LaunchError(f"{where}: executable {exe!r} is not on PATH")
            else:
                prefix = [found]
        else:
            raise LaunchError(f"{where}: needs 'module' or 'executable'")
        ros_nodes = [str(r) for r in n.get("ros_nodes") or []]
        module = str(n["module"]) if "module" in n else None
        _check_overrides(extra, name, module, ros_nodes)
        params: list[Path | dict] = []
        for p in n.get("parameters") or []:
            if isinstance(p, dict):
                if ros_nodes and not set(p) <= set(ros_nodes):
                    raise LaunchError(f"{where}: a parameters dict of a multi-node process must be keyed by its "
                                      f"ros_nodes {ros_nodes}, got keys {sorted(p)}")
                try:
                    _check_overrides(p if ros_nodes else {name: p}, name, module, ros_nodes)
                except LaunchError as exc:
                    raise LaunchError(f"{where}: {exc}".replace("override ", "parameter ", 1)) from None
                params.append(dict(p))
            elif isinstance(p, str):
                f = find_file(p, base)
                if not f.exists() and n.get("enabled", True):
                    raise LaunchError(f"{where}: parameter file {p!r} not found (looked next to {path})")
                params.append(f)
            else:
                raise LaunchError(f"{where}: parameters entry {p!r} is neither a file nor a dict")
        if name in extra:
            params.append(extra.pop(name) if not ros_nodes else {name: extra.pop(name)})
        for r in ros_nodes:
            if r in extra and r != name:
                params.append({r: extra.pop(r)})
        env = {str(k): str(v) for k, v in (n.get("env") or {}).items()}
        nodes.append(NodeSpec(name=name, cmd_prefix=prefix, params=params, remappings=_remaps(n.get("remappings"),
                              where), env=env, required=bool(n.get("required", True)), end=bool(n.get("end", False)),
                              enabled=bool(n.get("enabled", True)), args=[str(a) for a in n.get("arguments") or []],
                              ros_nodes=ros_nodes))
    names = [n.name for n in nodes]
    dup = {x for x in names if names.count(x) > 1}
    if dup:
        raise LaunchError(f"launch config {path}: node names must be unique ({sorted(dup)})")
    if extra:
        raise LaunchError(f"overrides name unknown nodes: {sorted(extra)} (nodes: {names})")
    transport = str(opts.get("transport", "shm"))
    if transport not in ("shm", "default"):
        raise LaunchError(f"{path}: launch.transport must be 'shm' or 'default', not {transport!r}")
    dom = opts.get("domain_id")
    return LaunchConfig(path=path, nodes=nodes, transport=transport, domain_id=None if dom is None else int(dom),
                        discovery_range=str(opts.get("discovery_range", "LOCALHOST")),
                        grace_period_s=float(opts.get("grace_period_s", 5.0)),
                        check_domain_s=float(opts.get("check_domain_s", 1.5)))


def node_discovery_range(cfg: LaunchConfig) -> str:
    """The nodes' ``ROS_AUTOMATIC_DISCOVERY_RANGE`` for the launch's ``discovery_range``.

    With the SHM-only transport, ``LOCALHOST`` is passed as ``SYSTEM_DEFAULT``. Why: in its LOCALHOST
    mode the Jazzy rmw replaces the profile's transports by its own shared memory plus a UDP transport
    bound to every interface (so a peer on the network could reach the graph), while the SHM-only
    profile, which ``SYSTEM_DEFAULT`` leaves in force, opens no socket at all and cannot leave the host.
    """
    if cfg.transport == "shm" and cfg.discovery_range == "LOCALHOST":
        return "SYSTEM_DEFAULT"
    return cfg.discovery_range


def tool_env_hint(env: dict[str, str]) -> str:
    """What another shell exports to see this graph with ROS tools (``ros2 topic echo`` ...)."""
    keys = ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "FASTDDS_DEFAULT_PROFILES_FILE")
    return "export " + " ".join(f"{k}={env[k]}" for k in keys if env.get(k))


def graph_env(cfg: LaunchConfig, base: dict[str, str] | None = None) -> dict[str, str]:
    """Environment shared by all nodes: discovery range, domain id, transport profile, unbuffered logs,
    passive OpenMP waiting."""
    env = dict(os.environ if base is None else base)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = node_discovery_range(cfg)
    if cfg.domain_id is not None:
        env["ROS_DOMAIN_ID"] = str(cfg.domain_id)
    elif "ROS_DOMAIN_ID" not in env:
        env["ROS_DOMAIN_ID"] = str(random.Random(os.getpid()).randint(1, 101))
    env.setdefault("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp")
    if cfg.transport == "shm":
        prof = str(find_file(SHM_PROFILE, cfg.path.resolve().parent))
        env["FASTRTPS_DEFAULT_PROFILES_FILE"] = prof
        env["FASTDDS_DEFAULT_PROFILES_FILE"] = prof
    else:
        env.pop("FASTRTPS_DEFAULT_PROFILES_FILE", None)
        env.pop("FASTDDS_DEFAULT_PROFILES_FILE", None)
    env["PYTHONUNBUFFERED"] = "1"
    # several nodes share the cores: OpenMP threads that spin while waiting steal them from the other
    # processes (rendering with 2 torch threads under load 3.5: 850 ms vs 105 ms with PASSIVE)
    env.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    env.setdefault("RCUTILS_COLORIZED_OUTPUT", "0")
    env.setdefault("RCUTILS_LOGGING_BUFFERED_STREAM", "0")
    return env


def node_command(spec: NodeSpec, tmpdir: Path) -> list[str]:
    cmd = [*spec.cmd_prefix, *spec.args, "--ros-args"]
    if not spec.ros_nodes:
        cmd += ["-r", f"__node:={spec.name}"]
    for i, p in enumerate(spec.params):
        if isinstance(p, dict):
            f = tmpdir / f"{spec.name}_{i}.yaml"
            doc = ({k: {"ros__parameters": v} for k, v in p.items()} if spec.ros_nodes
                   else {spec.name: {"ros__parameters": p}})
            f.write_text(yaml.safe_dump(doc))
            p = f
        cmd += ["--params-file", str(p)]
    for a, b in spec.remappings:
        cmd += ["-r", f"{a}:={b}"]
    return cmd


def _pump(name: str, stream: TextIO, out: TextIO, lock: threading.Lock, width: int) -> None:
    for line in iter(stream.readline, ""):
        with lock:
            out.write(f"[{name:<{width}}] {line if line.endswith(chr(10)) else line + chr(10)}")
            out.flush()
    stream.close()


def _set_pdeathsig() -> None:
    """Children die with the launcher even when it is SIGKILLed (Linux)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except Exception:  # noqa: S110 - not Linux: best effort
        pass


PROBE = """
import json, sys, time
import rclpy
rclpy.init()
node = rclpy.create_node("scim_launch_probe")
names, t0 = set(), time.monotonic()
while time.monotonic() - t0 < float(sys.argv[1]):
    rclpy.spin_once(node, timeout_sec=0.1)
    names |= {n for n, _ns in node.get_node_names_and_namespaces()}
print(json.dumps(sorted(names - {"scim_launch_probe"})))
"""


def nodes_on_domain(env: dict[str, str], seconds: float) -> list[str] | None:
    """Names of the ROS nodes already running on ``env``'s domain and transport (None: rclpy is missing here)."""
    try:
        res = subprocess.run([sys.executable, "-c", PROBE, str(seconds)], env=env, capture_output=True, text=True,
                             timeout=seconds + 30)
        return list(json.loads(res.stdout.strip().splitlines()[-1])) if res.returncode == 0 else None
    except (subprocess.TimeoutExpired, ValueError, IndexError):
        return None


def node_processes(launcher_pid: int) -> dict[str, int]:
    """The node processes a running launch started (Linux ``/proc``): node module (``player_node``, ...) -> pid;
    for tools that watch or stop one node of a graph."""
    out: dict[str, int] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, IndexError, ValueError):
            continue
        if ppid == launcher_pid and "scim_ros.ros.nodes." in cmd:
            out[cmd.split("scim_ros.ros.nodes.", 1)[1].split()[0]] = int(d.name)
    return out


def ros_node_names(spec: NodeSpec) -> list[str]:
    """The rclpy node names a process runs (a multi-node process: its ros_nodes)."""
    return list(spec.ros_nodes) or [spec.name]


class Launcher:
    """Runs a :class:`LaunchConfig`; :meth:`run` returns the exit code of the launch."""

    def __init__(self, cfg: LaunchConfig, out: TextIO | None = None) -> None:
        self.cfg = cfg
        self.out = out or sys.stdout
        self.procs: dict[str, subprocess.Popen] = {}
        self.pumps: list[threading.Thread] = []
        self.lock = threading.Lock()
        self._signal: int | None = None

    def say(self, msg: str) -> None:
        with self.lock:
            self.out.write(f"[launch] {msg}\n")
            self.out.flush()

    def start(self, tmpdir: Path) -> None:
        env = graph_env(self.cfg)
        nodes = [n for n in self.cfg.nodes if n.enabled]
        width = max([len(n.name) for n in nodes] + [6])
        self.say(f"domain {env['ROS_DOMAIN_ID']}, transport {self.cfg.transport}, "
                 f"{len(nodes)} nodes: {', '.join(n.name for n in nodes)}")
        self.say(f"to see the graph from another shell: {tool_env_hint(env)}")
        if self.cfg.check_domain_s > 0:
            running = set(nodes_on_domain(env, self.cfg.check_domain_s) or [])
            clash = sorted(running & {r for n in nodes for r in ros_node_names(n)})
            if clash:
                raise LaunchError(f"domain {env['ROS_DOMAIN_ID']} already runs nodes named {clash} (another graph?): "
                                  f"its frames and this graph's would mix; stop it or give this launch its own "
                                  f"domain (launch.domain_id, --domain-id, or ROS_DOMAIN_ID)")
        for spec in nodes:
            cmd = node_command(spec, tmpdir)
            p = subprocess.Popen(cmd, env={**env, **spec.env}, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                 stdin=subprocess.DEVNULL, text=True, bufsize=1, start_new_session=True,
                                 preexec_fn=_set_pdeathsig if sys.platform.startswith("linux") else None)
            self.procs[spec.name] = p
            t = threading.Thread(target=_pump, args=(spec.name, p.stdout, self.out, self.lock, width), daemon=True)
            t.start()
            self.pumps.append(t)

    def stop_all(self) -> bool:
        """SIGINT to every running node, then SIGTERM, then SIGKILL after the grace period; True when the SIGINT
        was enough."""
        clean = True
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
            alive = [p for p in self.procs.values() if p.poll() is None]
            if not alive:
                break
            clean = clean and sig == signal.SIGINT
            for p in alive:
                try:
                    p.send_signal(sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + (self.cfg.grace_period_s if sig != signal.SIGKILL else 5.0)
            while time.monotonic() < deadline and any(p.poll() is None for p in alive):
                time.sleep(0.05)
            if sig != signal.SIGKILL and any(p.poll() is None for p in alive):
                left = [n for n, p in self.procs.items() if p.poll() is None]
                self.say(f"{', '.join(left)} still running after {signal.Signals(sig).name}; escalating")
        return clean

    def run(self) -> int:
        specs = {n.name: n for n in self.cfg.nodes if n.enabled}
        if not specs:
            self.say("no enabled node in the config")
            return 2
        old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}

        def on_signal(signum: int, _frame: Any) -> None:
            self._signal = signum

        for s in old:
            signal.signal(s, on_signal)
        code = 0
        reported: set[str] = set()
        try:
            with tempfile.TemporaryDirectory(prefix="scim_launch_") as tmp:
                self.start(Path(tmp))
                while True:
                    if self._signal is not None:
                        self.say(f"{signal.Signals(self._signal).name}: stopping all nodes")
                        code = 130 if self._signal == signal.SIGINT else 143
                        break
                    finished = {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}
                    stop = False
                    for name, rc in finished.items():
                        if name in reported:
                            continue
                        reported.add(name)
                        spec = specs[name]
                        if rc != 0 and spec.required:
                            self.say(f"{name} failed (exit {rc}): stopping all nodes")
                            code, stop = 1, True
                        elif rc != 0:
                            self.say(f"{name} exited with {rc} (not required)")
                        elif spec.end:
                            self.say(f"{name} finished: end of the launch")
                            stop = True
                        else:
                            self.say(f"{name} finished")
                    if stop or len(finished) == len(self.procs):
                        break
                    time.sleep(0.05)
                clean = self.stop_all()
                for t in self.pumps:
                    t.join(timeout=2.0)
                stopped = {n: p.poll() for n, p in self.procs.items() if n not in reported}
                for name, rc in stopped.items():
                    self.say(f"{name} stopped (exit {rc})")
                # scim_ros nodes exit 0 on SIGINT (runtime.run_node): a launch stopped by a signal is then a success
                if self._signal is not None and clean and all(rc == 0 for rc in stopped.values()):
                    code = 0
        finally:
            for s, h in old.items():
                signal.signal(s, h)
        return code


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="scim launch", description="start a scim_ros node graph (one process per node)")
    ap.add_argument("config", help="launch config: a path, or the name of one shipped in the package (graph_online.yaml, graph_demo.yaml)")
    ap.add_argument("-p", "--param", action="append", default=[], metavar="NODE.PARAM=VALUE",
                    help="override a node parameter (VALUE is YAML), e.g. -p player.bag=bags/scene")
    ap.add_argument("--transport", choices=("shm", "default"), help="override launch.transport")
    ap.add_argument("--domain-id", type=int, help="override the ROS domain id")
    ap.add_argument("--grace", type=float, help="seconds between SIGINT, SIGTERM and SIGKILL on shutdown")
    ap.add_argument("--dry-run", action="store_true", help="print the node commands and exit")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    try:
        cfg = load_config(find_file(args.config, Path.cwd()), args.param)
    except LaunchError as exc:
        print(f"scim launch: {exc}", file=sys.stderr)
        return 2
    if args.transport:
        cfg.transport = args.transport
    if args.domain_id is not None:
        cfg.domain_id = args.domain_id
    if args.grace is not None:
        cfg.grace_period_s = args.grace
    if args.dry_run:
        with tempfile.TemporaryDirectory() as tmp:
            for n in cfg.nodes:
                if n.enabled:
                    print(f"{n.name}: {' '.join(node_command(n, Path(tmp)))}")
        return 0
    try:
        return Launcher(cfg).run()
    except LaunchError as exc:
        print(f"scim launch: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
