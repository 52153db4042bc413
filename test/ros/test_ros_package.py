"""scim_ros as a ROS 2 package: what ``colcon build`` installs and what ``ros2 run`` / ``ros2 launch`` use.

Without a full ROS install: the package metadata is checked statically (setup.py / setup.cfg /
package.xml / resource marker), and launch/scim.launch.py is evaluated against fake ``launch`` and
``launch_ros`` modules that mimic the Jazzy API (constructor signatures, OpaqueFunction, launch
configurations, environment actions, Node command line, OnProcessExit), then compared with what
``scim launch`` (scim_ros.ros.launcher) runs for the same config. With ``colcon`` on PATH the real
build runs too (tools/check_colcon.py).
"""

from __future__ import annotations

import ast
import configparser
import importlib.util
import os
import re
import runpy
import shutil
import subprocess
import sys
import types
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml

from scim_ros.ros import launcher

REPO = Path(__file__).resolve().parents[2]
PKG = "scim_ros"
LAUNCH_FILE = REPO / "launch" / "scim.launch.py"
GRAPHS = sorted(p.name for p in (REPO / "scim_ros" / "config").glob("graph_*.yaml"))


# --------------------------------------------------------------------------- package metadata


def setup_kwargs() -> dict:
    """The keyword arguments setup.py passes to ``setuptools.setup`` (run in the repo, nothing built)."""
    import setuptools

    captured: dict = {}
    real, cwd = setuptools.setup, os.getcwd()
    setuptools.setup = lambda **kw: captured.update(kw)
    try:
        os.chdir(REPO)  # setup.py globs launch/*.py and config/* relative to its folder
        runpy.run_path(str(REPO / "setup.py"), run_name="__main__")
    finally:
        setuptools.setup, _ = real, os.chdir(cwd)
    return captured


def console_scripts(kw: dict | None = None) -> dict[str, str]:
    """``{name: "module:function"}`` of setup.py's console scripts."""
    kw = setup_kwargs() if kw is None else kw
    out = {}
    for entry in kw["entry_points"]["console_scripts"]:
        name, _, target = (s.strip() for s in entry.partition("="))
        out[name] = target
    return out


def package_xml() -> ET.Element:
    return ET.parse(REPO / "package.xml").getroot()


def test_setup_cfg_puts_scripts_where_ros2_run_looks() -> None:
    """ros2 run/launch find executables in <prefix>/lib/<package>/, not bin/ (ament_python convention)."""
    cfg = configparser.ConfigParser()
    assert cfg.read(REPO / "setup.cfg"), "setup.cfg is missing"
    assert cfg.get("develop", "script_dir") == f"$base/lib/{PKG}"  # colcon build --symlink-install
    assert cfg.get("install", "install_scripts") == f"$base/lib/{PKG}"  # colcon build


def test_data_files_cover_share_tree() -> None:
    kw = setup_kwargs()
    data = {dst: sorted(src) for dst, src in kw["data_files"]}
    marker = REPO / "resource" / PKG
    assert marker.is_file(), "ament index marker resource/scim_ros is missing"
    assert data["share/ament_index/resource_index/packages"] == [f"resource/{PKG}"]
    assert data[f"share/{PKG}"] == ["package.xml"]
    launch = sorted(str(p.relative_to(REPO)) for p in (REPO / "launch").glob("*.py"))
    assert launch and data[f"share/{PKG}/launch"] == launch
    config = sorted(str(p.relative_to(REPO)) for p in (REPO / "scim_ros" / "config").iterdir()
                    if p.suffix in (".yaml", ".yml", ".xml", ".rviz"))
    assert launch_config_names() <= {Path(c).name for c in config}
    assert data[f"share/{PKG}/config"] == config, "every file in scim_ros/config/ must be installed to share/scim_ros/config"
    assert {"scim_ros.ros", "scim_ros.ros.nodes", "scim_ros.data", "scim_ros.discovery", "scim_ros.cli"} <= set(kw["packages"])


def launch_config_names() -> set[str]:
    """Parameter/profile files that the shipped graphs reference."""
    names = {launcher.SHM_PROFILE}
    for g in GRAPHS:
        for n in yaml.safe_load((REPO / "scim_ros" / "config" / g).read_text())["nodes"]:
            names |= {p for p in n.get("parameters") or [] if isinstance(p, str)}
    return names | set(GRAPHS)


def test_names_versions_and_manifest_agree() -> None:
    """colcon only treats the package as ros.ament_python when catkin_pkg accepts package.xml."""
    kw = setup_kwargs()
    root = package_xml()
    assert root.get("format") == "3"
    assert root.findtext("name") == kw["name"] == PKG
    assert root.findtext("version") == kw["version"]
    assert root.findtext("export/build_type") == "ament_python"
    for m in root.findall("maintainer") + root.findall("author"):
        # catkin_pkg's e-mail check: an invalid one makes colcon ignore package.xml (type 'python')
        email = m.get("email") or ""
        assert re.fullmatch(r"[-a-zA-Z0-9_%+]+(\.[-a-zA-Z0-9_%+]+)*@[-a-zA-Z0-9%]+(\.[-a-zA-Z0-9%]+)*\.[a-zA-Z]{2,}",
                            email), f"package.xml: maintainer e-mail {email!r} is rejected by catkin_pkg"
    assert root.findtext("license") and root.findtext("description")
    from scim_ros import __version__

    assert __version__ == kw["version"]
    try:
        from catkin_pkg.package import parse_package
    except ImportError:
        return
    parse_package(str(REPO / "package.xml")).validate()


def test_every_node_console_script_has_a_main() -> None:
    scripts = console_scripts()
    nodes = {p.stem for p in (REPO / "scim_ros" / "ros").glob("*_node.py")}
    assert nodes <= set(scripts), f"node modules without a console script: {sorted(nodes - set(scripts))}"
    assert scripts["scim"] == "scim_ros.cli.main:main"
    for name, target in scripts.items():
        module, _, func = target.partition(":")
        spec = importlib.util.find_spec(module)
        assert spec is not None and spec.origin, f"console script {name}: module {module} not found"
        tree = ast.parse(Path(spec.origin).read_text())
        assert any(isinstance(n, ast.FunctionDef) and n.name == func for n in tree.body), \
            f"console script {name}: {module} has no top-level {func}()"
        if name.endswith("_node"):
            assert module == f"scim_ros.ros.nodes.{name}", f"{name} points at {module}"


def _ros_packages() -> set[str]:
    """Known ROS package names: the ament index of this environment plus full-ROS-only ones."""
    idx = Path(sys.prefix) / "share" / "ament_index" / "resource_index" / "packages"
    known = {p.name for p in idx.iterdir()} if idx.is_dir() else set()
    return known | {"rclpy", "tf2_ros", "launch", "launch_ros", "ament_index_python", "builtin_interfaces",
                    "rcl_interfaces", "rosgraph_msgs"}


def _imported_top_modules(paths: list[Path]) -> dict[str, set[str]]:
    out: dict[str, set[str]] = {}
    for f in paths:
        for node in ast.walk(ast.parse(f.read_text())):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for n in names:
                out.setdefault(n.split(".")[0], set()).add(str(f.relative_to(REPO)))
    return out


def test_package_xml_exec_depends_match_ros_imports() -> None:
    """rosdep installs what package.xml declares: every ROS package the code imports must be there."""
    files = sorted((REPO / "scim_ros").rglob("*.py")) + sorted((REPO / "launch").glob("*.py"))
    imported = _imported_top_modules(files)
    known = _ros_packages()
    ros_imports = {m for m in imported if m in known or re.search(r"_(msgs|srvs|interfaces)$", m)}
    assert {"rclpy", "sensor_msgs", "std_msgs", "launch", "launch_ros"} <= ros_imports  # the scan works
    declared = {e.text.strip() for tag in ("exec_depend", "depend") for e in package_xml().findall(tag)}
    missing = {m: sorted(imported[m]) for m in sorted(ros_imports - declared)}
    assert not missing, f"package.xml lacks <exec_depend> for ROS packages imported by: {missing}"
    unused = {d for d in declared if not d.startswith("python3-")} - ros_imports
    assert not unused, f"package.xml declares ROS packages nothing imports: {sorted(unused)}"
    assert {"python3-numpy", "python3-yaml"} <= declared


# --------------------------------------------------------------------------- fake launch / launch_ros


class FakeContext:
    """What the actions see: launch configurations and the environment of the processes to start."""

    def __init__(self, arguments: dict[str, str], environ: dict[str, str]) -> None:
        self.launch_configurations = dict(arguments)
        self.environment = dict(environ)


def _perform(value, context: FakeContext) -> str:
    return value.perform(context) if hasattr(value, "perform") else str(value)


def _fake_launch_modules(tmpdir: Path) -> dict[str, types.ModuleType]:
    """``launch``, ``launch.actions``, ... and ``launch_ros.actions`` with the Jazzy signatures."""

    class Action:
        def execute(self, context: FakeContext):
            return None

    class LaunchDescription:
        def __init__(self, initial_entities=None, *, deprecated_reason=None) -> None:
            self.entities = list(initial_entities or [])

        def add_action(self, action) -> None:
            self.entities.append(action)

    class DeclareLaunchArgument(Action):
        def __init__(self, name, *, default_value=None, description=None, choices=None, **kwargs) -> None:
            self.name, self.default_value, self.description, self.choices = name, default_value, description, choices

        def execute(self, context):
            if self.name not in context.launch_configurations:
                if self.default_value is None:
                    raise RuntimeError(f"launch argument {self.name!r} is required")
                context.launch_configurations[self.name] = _perform(self.default_value, context)

    class SetEnvironmentVariable(Action):
        def __init__(self, name, value, **kwargs) -> None:
            self.name, self.value = name, value

        def execute(self, context):
            context.environment[_perform(self.name, context)] = _perform(self.value, context)

    class UnsetEnvironmentVariable(Action):
        def __init__(self, name, **kwargs) -> None:
            self.name = name

        def execute(self, context):
            context.environment.pop(_perform(self.name, context), None)

    class OpaqueFunction(Action):
        def __init__(self, *, function, args=None, kwargs=None, **left) -> None:
            assert callable(function)
            self.function, self.args, self.kwargs = function, list(args or []), dict(kwargs or {})

        def execute(self, context):
            return self.function(context, *self.args, **self.kwargs)

    class RegisterEventHandler(Action):
        def __init__(self, event_handler, **kwargs) -> None:
            self.event_handler = event_handler

    class EmitEvent(Action):
        def __init__(self, *, event, **kwargs) -> None:
            self.event = event

    class OnProcessExit:
        def __init__(self, *, target_action=None, on_exit, **kwargs) -> None:
            self.target_action, self.on_exit = target_action, on_exit

    class Shutdown:
        def __init__(self, *, reason="reason not given", **kwargs) -> None:
            self.reason = reason

    class LaunchConfiguration:
        def __init__(self, variable_name, *, default=None) -> None:
            self.variable_name, self.default = variable_name, default

        def perform(self, context):
            if self.variable_name in context.launch_configurations:
                return context.launch_configurations[self.variable_name]
            if self.default is None:
                raise KeyError(f"launch configuration {self.variable_name!r} does not exist")
            return _perform(self.default, context)

    class EnvironmentVariable:
        def __init__(self, name, *, default_value="") -> None:
            self.name, self.default_value = name, default_value

        def perform(self, context):
            return context.environment.get(_perform(self.name, context), _perform(self.default_value, context))

    execute_process_kwargs = {"cmd", "prefix", "name", "cwd", "env", "additional_env", "shell", "sigterm_timeout",
                              "sigkill_timeout", "emulate_tty", "output", "output_format", "log_cmd",
                              "cached_output", "on_exit", "respawn", "respawn_delay", "respawn_max_retries"}

    class Node(Action):
        """launch_ros.actions.Node: ``<lib>/<package>/<executable> ARGS --ros-args -r __node:=N ...``."""

        def __init__(self, *, executable, package=None, name=None, namespace=None, exec_name=None,
                     parameters=None, remappings=None, ros_arguments=None, arguments=None, **kwargs) -> None:
            unknown = set(kwargs) - execute_process_kwargs
            if unknown:
                raise TypeError(f"Node() got unexpected keyword arguments {sorted(unknown)}")
            if parameters is not None and (isinstance(parameters, str) or not isinstance(parameters, list | tuple)):
                raise TypeError(f"Expecting list of parameters, got {parameters}")
            self.package, self.executable, self.node_name, self.namespace = package, executable, name, namespace
            self.parameters, self.remappings = list(parameters or []), list(remappings or [])
            self.ros_arguments, self.arguments, self.kwargs = list(ros_arguments or []), list(arguments or []), kwargs

        def cmd(self) -> list[str]:
            cmd = [self.executable, *self.arguments]
            if self.ros_arguments:
                cmd += ["--ros-args", *self.ros_arguments]
            cmd += ["--ros-args"]
            if self.node_name is not None:
                cmd += ["-r", f"__node:={self.node_name}"]
            for i, p in enumerate(self.parameters):
                if isinstance(p, dict):  # launch_ros: a dict applies to every node of the process
                    f = tmpdir / f"launch_params_{id(self)}_{i}.yaml"
                    f.write_text(yaml.safe_dump({"/**": {"ros__parameters": p}}))
                    p = str(f)
                cmd += ["--params-file", str(p)]
            for a, b in self.remappings:
                cmd += ["-r", f"{a}:={b}"]
            return cmd

    mods = {n: types.ModuleType(n) for n in ("launch", "launch.actions", "launch.event_handlers", "launch.events",
                                             "launch.substitutions", "launch_ros", "launch_ros.actions")}
    mods["launch"].LaunchDescription = LaunchDescription
    for cls in (DeclareLaunchArgument, SetEnvironmentVariable, UnsetEnvironmentVariable, OpaqueFunction,
                RegisterEventHandler, EmitEvent):
        setattr(mods["launch.actions"], cls.__name__, cls)
    mods["launch.event_handlers"].OnProcessExit = OnProcessExit
    mods["launch.events"].Shutdown = Shutdown
    mods["launch.substitutions"].LaunchConfiguration = LaunchConfiguration
    mods["launch.substitutions"].EnvironmentVariable = EnvironmentVariable
    mods["launch_ros.actions"].Node = Node
    for parent in ("launch", "launch_ros"):
        for n, m in mods.items():
            if n.startswith(parent + "."):
                setattr(mods[parent], n.split(".", 1)[1], m)
    return mods


class Launched:
    """The outcome of running a launch description's actions in order (no processes started)."""

    def __init__(self, context: FakeContext, nodes: list, handlers: list, arguments: dict) -> None:
        self.context, self.nodes, self.handlers, self.arguments = context, nodes, handlers, arguments

    def exit(self, node, returncode: int):
        """Shutdown reasons that the OnProcessExit handlers of ``node`` emit for this exit code."""
        out = []
        for h in self.handlers:
            if h.target_action is node:
                actions = h.on_exit(types.SimpleNamespace(returncode=returncode, action=node), self.context) or []
                out += [a.event.reason for a in actions if type(a).__name__ == "EmitEvent"]
        return out


def load_launch_file(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, path: Path = LAUNCH_FILE):
    for name, mod in _fake_launch_modules(tmp_path).items():
        monkeypatch.setitem(sys.modules, name, mod)
    spec = importlib.util.spec_from_file_location("scim_launch_under_test", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.HAVE_LAUNCH
    return mod


def run_launch(mod, arguments: dict[str, str] | None = None, environ: dict[str, str] | None = None) -> Launched:
    """``ros2 launch scim_ros scim.launch.py k:=v ...`` up to the point where processes would start."""
    desc = mod.generate_launch_description()
    assert type(desc).__name__ == "LaunchDescription"
    context = FakeContext(arguments or {}, environ or {})
    nodes, handlers, declared = [], [], {}
    todo = list(desc.entities)
    while todo:
        action = todo.pop(0)
        kind = type(action).__name__
        if kind == "DeclareLaunchArgument":
            declared[action.name] = action
        elif kind == "Node":
            nodes.append(action)
        elif kind == "RegisterEventHandler":
            handlers.append(action.event_handler)
        todo[:0] = list(action.execute(context) or [])
    unknown = set(arguments or {}) - set(declared)
    assert not unknown, f"launch arguments {unknown} are not declared"
    return Launched(context, nodes, handlers, declared)


def _params_docs(cmd: list[str]) -> list:
    return [yaml.safe_load(Path(cmd[i + 1]).read_text()) for i, a in enumerate(cmd) if a == "--params-file"]


def _without_params(cmd: list[str]) -> list[str]:
    skip = {i + 1 for i, a in enumerate(cmd) if a == "--params-file"}
    return [a if a != "--params-file" else "<params>" for i, a in enumerate(cmd) if i not in skip]


def assert_same_graph(launched: Launched, cfg: launcher.LaunchConfig, tmp_path: Path, base_env: dict) -> None:
    """ros2 launch starts what ``scim launch`` starts: same processes, command lines, parameters, env."""
    scripts = console_scripts()
    enabled = [n for n in cfg.nodes if n.enabled]
    assert [n.node_name or "" for n in launched.nodes] == [("" if s.ros_nodes else s.name) for s in enabled]
    scim_dir = tmp_path / "scim_launch"
    scim_dir.mkdir(exist_ok=True)
    for node, spec in zip(launched.nodes, enabled):
        assert node.package == PKG
        assert node.executable in scripts, f"{node.executable} is not a console script of setup.py"
        module = scripts[node.executable].partition(":")[0]
        theirs = launcher.node_command(spec, scim_dir)
        if theirs[1:2] == ["-m"]:
            assert theirs[:3] == [sys.executable, "-m", module], "the launcher runs another module"
            theirs = theirs[2:]
        else:  # `executable:` entries run the console script found on PATH
            assert Path(theirs[0]).name == node.executable
        ours = node.cmd()
        assert _without_params(ours)[1:] == _without_params(theirs)[1:], spec.name
        assert _params_docs(ours) == _params_docs(theirs), spec.name
        for p in node.parameters:  # only files (dicts are keyed files like the launcher's)
            assert isinstance(p, str) and Path(p).is_file(), p
        assert (node.kwargs.get("additional_env") or {}) == spec.env
        assert node.kwargs.get("output") == "screen"
    want = launcher.graph_env(cfg, base_env)
    got = launched.context.environment
    for var in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "RMW_IMPLEMENTATION", "PYTHONUNBUFFERED",
                *("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")):
        assert got.get(var) == want.get(var), var


BASE_ENV = {"ROS_DOMAIN_ID": "42", "PATH": "/usr/bin"}


@pytest.mark.parametrize("graph", GRAPHS)
def test_launch_file_starts_the_launcher_graph(graph: str, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    mod = load_launch_file(monkeypatch, tmp_path)
    args = {} if graph == "graph_online.yaml" else {"config": graph}  # graph_online is the default
    launched = run_launch(mod, args, BASE_ENV)
    assert set(launched.arguments) == {"config", "params", "transport", "domain_id"}
    path = REPO / "scim_ros" / "config" / graph
    cfg = launcher.load_config(path)
    assert_same_graph(launched, cfg, tmp_path, BASE_ENV)
    env = launched.context.environment
    assert env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "SYSTEM_DEFAULT"   # LOCALHOST over the SHM-only profile
    profile = REPO / "scim_ros" / "config" / "fastdds_shm.xml"
    assert env["FASTRTPS_DEFAULT_PROFILES_FILE"] == env["FASTDDS_DEFAULT_PROFILES_FILE"] == str(profile.resolve())
    assert env["RMW_IMPLEMENTATION"] == "rmw_fastrtps_cpp" and env["ROS_DOMAIN_ID"] == "42"
    names = [n.node_name for n in launched.nodes]
    assert names == ["player", "segmentation", None, "recorder"]  # None: the mapper process is not renamed
    mapper = launched.nodes[2]
    assert mapper.executable == "discovery_node"
    assert _params_docs(mapper.cmd()) == [{n: {"ros__parameters": {"use_sim_time": True}}
                                           for n in ("mapping", "rendering", "discovery")}]   # the bag's clock
    for node in launched.nodes:
        for p in node.parameters:
            assert Path(p).parent in (REPO / "scim_ros" / "config", tmp_path) or Path(p).parent.name.startswith("scim_launch_")


def test_launch_arguments_override_like_scim_launch(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    mod = load_launch_file(monkeypatch, tmp_path)
    overrides = ["player.bag=bags/x", "player.rate=2.0", "mapping.voxel_size=0.05", "recorder.topics=[/a, /b]"]
    environ = {**BASE_ENV, "FASTRTPS_DEFAULT_PROFILES_FILE": "/old.xml", "RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}
    launched = run_launch(mod, {"config": str(REPO / "scim_ros" / "config" / "graph_demo.yaml"), "params": " ; ".join(overrides),
                                "transport": "default", "domain_id": "7"}, environ)
    cfg = launcher.load_config(REPO / "scim_ros" / "config" / "graph_demo.yaml", overrides)
    cfg.transport, cfg.domain_id = "default", 7
    assert_same_graph(launched, cfg, tmp_path, environ)
    env = launched.context.environment
    assert "FASTRTPS_DEFAULT_PROFILES_FILE" not in env and "FASTDDS_DEFAULT_PROFILES_FILE" not in env
    assert env["ROS_DOMAIN_ID"] == "7" and env["RMW_IMPLEMENTATION"] == "rmw_cyclonedds_cpp"  # the user's RMW
    player = _params_docs(launched.nodes[0].cmd())[-1]
    assert player == {"player": {"ros__parameters": {"bag": "bags/x", "rate": 2.0}}}
    mapper = _params_docs(launched.nodes[2].cmd())[-1]
    assert mapper == {"mapping": {"ros__parameters": {"voxel_size": 0.05}}}
    assert _params_docs(launched.nodes[3].cmd())[-1]["recorder"]["ros__parameters"] == {"topics": ["/a", "/b"]}
    assert mod.split_overrides(" a.x=1;; b.y=[1, 2] ;") == ["a.x=1", "b.y=[1, 2]"]


def test_exit_handlers_follow_required_and_end(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    cfg = tmp_path / "g.yaml"
    cfg.write_text(yaml.safe_dump({"launch": {"transport": "shm"}, "nodes": [
        {"name": "player", "executable": "player_node", "parameters": [{"rate": 2.0}], "required": False,
         "remappings": ["/a:=/b"], "arguments": ["--extra"], "env": {"OMP_NUM_THREADS": 1}},
        {"name": "segmentation", "module": "scim_ros.ros.nodes.segmentation_node", "parameters": [{"batch_size": 2}]},
        {"name": "trainer", "module": "scim_ros.ros.nodes.trainer_node", "enabled": False},
        {"name": "recorder", "module": "scim_ros.ros.nodes.recorder_node", "parameters": [{"storage": "sqlite3"}], "end": True}]}))
    shutil.copy(REPO / "scim_ros" / "config" / "fastdds_shm.xml", tmp_path / "elsewhere.xml")  # the profile comes from config/
    mod = load_launch_file(monkeypatch, tmp_path)
    launched = run_launch(mod, {"config": str(cfg)}, BASE_ENV)
    assert_same_graph(launched, launcher.load_config(cfg), tmp_path, BASE_ENV)
    player, seg, rec = launched.nodes
    assert player.cmd()[:2] == ["player_node", "--extra"] and ["-r", "/a:=/b"] == player.cmd()[-2:]
    assert player.kwargs["additional_env"] == {"OMP_NUM_THREADS": "1"}
    assert launched.exit(player, 1) == [] and launched.exit(player, 0) == []  # not required, not the end
    assert launched.exit(seg, 0) == [] and launched.exit(seg, -2) == ["segmentation exited with -2"]
    assert launched.exit(rec, 0) == ["recorder exited with 0"] and launched.exit(rec, 3) == ["recorder exited with 3"]
    prof = launched.context.environment["FASTDDS_DEFAULT_PROFILES_FILE"]
    assert Path(prof).is_file() and Path(prof).name == "fastdds_shm.xml"


def test_bad_launch_input_names_the_problem(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    mod = load_launch_file(monkeypatch, tmp_path)
    bad = tmp_path / "bad.yaml"
    bad.write_text("nodes:\n  - {name: x, module: scim_ros.ros.nodes.player_node, parameters: [missing.yaml]}\n")
    with pytest.raises(launcher.LaunchError, match="missing.yaml"):
        run_launch(mod, {"config": str(bad)})
    with pytest.raises(launcher.LaunchError, match="unknown nodes"):
        run_launch(mod, {"params": "nobody.x=1"})
    with pytest.raises(launcher.LaunchError, match="NODE.PARAM=VALUE"):
        run_launch(mod, {"params": "player.bag"})
    with pytest.raises(ValueError, match="transport"):
        run_launch(mod, {"transport": "udp"})


def test_launch_file_without_ros_launch_says_what_to_use() -> None:
    if importlib.util.find_spec("launch_ros") is not None:
        pytest.skip("a real launch_ros is installed")
    spec = importlib.util.spec_from_file_location("scim_launch_plain", LAUNCH_FILE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert not mod.HAVE_LAUNCH
    with pytest.raises(RuntimeError, match="scim launch"):
        mod.generate_launch_description()


# --------------------------------------------------------------------------- an installed tree (colcon)


def check_install_tree(prefix: Path, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """What ros2 run / ros2 launch need from ``install/scim_ros`` (a colcon install prefix)."""
    share = prefix / "share" / PKG
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / PKG).is_file()
    assert (share / "package.xml").read_text() == (REPO / "package.xml").read_text()
    for name in console_scripts():
        exe = prefix / "lib" / PKG / name
        assert exe.is_file() and os.access(exe, os.X_OK), f"ros2 run {PKG} {name}: {exe} missing or not executable"
    for f in list((REPO / "scim_ros" / "config").iterdir()) + list((REPO / "launch").glob("*.py")):
        assert (share / f.parent.name / f.name).is_file(), f"{f.name} is not installed in {share / f.parent.name}"
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(prefix))
    mod = load_launch_file(monkeypatch, tmp_path, share / "launch" / LAUNCH_FILE.name)
    assert mod.config_dir() == share / "config"  # found through the ament index
    launched = run_launch(mod, {"params": "player.bag=bags/x"}, BASE_ENV)
    for node in launched.nodes:
        assert (prefix / "lib" / node.package / node.executable).is_file()
        for p in node.parameters:
            installed = share / "config" / Path(p).name  # a symlink into build/ after --symlink-install
            assert Path(p).is_file() and (installed.resolve() == Path(p).resolve() or "scim_launch_" in p), p
    cfg = launcher.load_config(share / "config" / "graph_online.yaml", ["player.bag=bags/x"])
    assert_same_graph(launched, cfg, tmp_path, BASE_ENV)
    prof = Path(launched.context.environment["FASTDDS_DEFAULT_PROFILES_FILE"])
    assert prof.resolve() == (share / "config" / "fastdds_shm.xml").resolve()


def test_installed_tree(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """Run by tools/check_colcon.py on the tree it built (SCIM_ROS_INSTALL=<install>/scim_ros)."""
    prefix = os.environ.get("SCIM_ROS_INSTALL")
    if not prefix:
        pytest.skip("SCIM_ROS_INSTALL is not set (tools/check_colcon.py sets it)")
    check_install_tree(Path(prefix), monkeypatch, tmp_path)


@pytest.mark.slow
def test_colcon_build(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    """``colcon build`` (plain and --symlink-install) of a copy of the repo, then the install-tree checks."""
    if shutil.which("colcon") is None:
        pytest.skip("colcon is not on PATH (tools/check_colcon.py makes a venv with it)")
    ws = tmp_path / "ws"
    res = subprocess.run([sys.executable, str(REPO / "tools" / "check_colcon.py"), "--workspace", str(ws),
                          "--no-venv", "--no-pytest"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-4000:] + res.stderr[-4000:]
    assert "FAIL" not in res.stdout and "PASS" in res.stdout
    for mode in ("install", "symlink"):
        check_install_tree(ws / f"install_{mode}" / PKG, monkeypatch, tmp_path)
