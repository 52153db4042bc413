"""``ros2 launch scim_ros scim.launch.py [config:=graph_online.yaml] [params:="player.bag=bags/x;..."]``.

For a full ROS 2 install (``colcon build`` + ``source install/setup.bash``). Builds launch_ros ``Node``
actions from the same YAML launch config that ``scim launch`` reads, parsed and checked by the same
code (:func:`scim_ros.ros.launcher.load_config`), so both start the same graph: the same nodes,
parameter files (dict parameters are written as the same keyed files), remappings, arguments, node
environment, transport profile and discovery range, and the same end/required semantics (a required
node failing or the ``end`` node exiting shuts the launch down).

Launch arguments (the ``scim launch`` options):

- ``config``: a launch config, a file name in share/scim_ros/config or a path (default graph_online.yaml)
- ``params``: ``NODE.PARAM=VALUE`` overrides (VALUE is YAML) separated by ``;``, like ``scim launch -p``;
  the shipped graphs need at least ``player.bag=...``
- ``transport``: ``shm`` | ``default`` (empty: the config's ``launch.transport``)
- ``domain_id``: ROS domain id (empty: the config's ``launch.domain_id``, else ``$ROS_DOMAIN_ID``; unlike
  ``scim launch``, no random domain is picked, so ``ros2`` tools of the same shell see the graph)
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import yaml

try:  # launch is only present in a full ROS install; the helpers below work without it
    from launch.actions import (
        DeclareLaunchArgument,
        EmitEvent,
        OpaqueFunction,
        RegisterEventHandler,
        SetEnvironmentVariable,
        UnsetEnvironmentVariable,
    )
    from launch.event_handlers import OnProcessExit
    from launch.events import Shutdown
    from launch.substitutions import EnvironmentVariable, LaunchConfiguration
    from launch_ros.actions import Node

    from launch import LaunchDescription
    HAVE_LAUNCH = True
except ImportError:  # pragma: no cover - exercised where ROS is absent
    HAVE_LAUNCH = False

PACKAGE = "scim_ros"
PROFILE_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")


def config_dir() -> Path:
    """Installed share/scim_ros/config, else the package's config folder in the source tree."""
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory(PACKAGE)) / "config"
    except Exception:
        return Path(__file__).resolve().parents[1] / "scim_ros" / "config"


def _resolve(name: str, base: Path) -> str:
    p = Path(os.path.expanduser(name))
    if p.is_absolute():
        return str(p)
    for cand in (base / p, config_dir() / p, Path.cwd() / p):
        if cand.exists():
            return str(cand.resolve())
    return str(base / p)


def _launcher():
    """scim_ros.ros.launcher (on PYTHONPATH once install/setup.bash is sourced)."""
    try:
        from scim_ros.ros import launcher
    except ImportError as exc:
        raise RuntimeError(f"scim_ros does not import ({exc}): source install/setup.bash of the workspace "
                           "that built scim_ros, and install its Python dependencies (README)") from exc
    return launcher


def split_overrides(text: str) -> list[str]:
    """``"a.x=1; b.y=[1, 2]"`` -> ``["a.x=1", "b.y=[1, 2]"]`` (``;`` separates, values may hold spaces)."""
    return [s.strip() for s in str(text or "").split(";") if s.strip()]


def _executable(raw: dict) -> str:
    """Console script of a config entry: ``module: scim_ros.ros.nodes.player_node`` -> ``player_node``."""
    if raw.get("executable"):
        return os.path.basename(str(raw["executable"]))
    return str(raw["module"]).rsplit(".", 1)[-1]


def node_specs(config_path: str | os.PathLike, overrides: list[str] | None = None) -> list[dict]:
    """The enabled nodes of a launch config as plain dicts, checked by ``load_config``.

    Keys: name, executable, parameters (file paths as str, dicts as given), remappings ([(from, to)]),
    arguments, env, required, end, ros_nodes (several rclpy nodes in one process: not renamed).
    """
    launcher = _launcher()
    path = Path(config_path)
    cfg = launcher.load_config(path, overrides)
    raw = {str(n["name"]): n for n in yaml.safe_load(path.read_text())["nodes"]}
    return [{"name": n.name, "executable": _executable(raw[n.name]),
             "parameters": [p if isinstance(p, dict) else str(p) for p in n.params],
             "remappings": list(n.remappings), "arguments": list(n.args), "env": dict(n.env),
             "required": n.required, "end": n.end, "ros_nodes": list(n.ros_nodes)}
            for n in cfg.nodes if n.enabled]


GRAPH_VARS = ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "PYTHONUNBUFFERED", "OMP_WAIT_POLICY")


def environment(config_path: str | os.PathLike, transport: str = "", domain_id: str = "") -> dict[str, str | None]:
    """Graph-wide environment of ``launcher.graph_env`` (name -> value, None = unset it) with two
    differences: no random domain id (without one in the config or the arguments the shell's
    ``$ROS_DOMAIN_ID`` is kept, so ros2 tools of that shell see the graph), and the SHM profile is
    also found in the installed share/scim_ros/config."""
    launcher = _launcher()
    path = Path(config_path)
    cfg = launcher.load_config(path)
    if str(transport).strip():
        if str(transport).strip() not in ("shm", "default"):
            raise ValueError(f"{path}: transport must be 'shm' or 'default', not {transport!r}")
        cfg.transport = str(transport).strip()
    if str(domain_id).strip():
        cfg.domain_id = int(domain_id)
    full = launcher.graph_env(cfg, {k: v for k, v in os.environ.items() if k == "OMP_WAIT_POLICY"})
    env: dict[str, str | None] = {k: full[k] for k in GRAPH_VARS if k in full}
    if cfg.domain_id is None:
        env.pop("ROS_DOMAIN_ID", None)
    prof = _resolve(launcher.SHM_PROFILE, path.resolve().parent) if cfg.transport == "shm" else None
    env.update(dict.fromkeys(PROFILE_VARS, prof))
    return env


def params_files(spec: dict, tmpdir: Path) -> list[str]:
    """Parameter files of a node; dicts become files keyed like ``scim launch`` writes them.

    launch_ros would write a dict as ``/**`` parameters (every node of the process) and flatten nested
    keys, which is wrong for a multi-node process whose dicts are keyed by its rclpy node names.
    """
    out = []
    for i, p in enumerate(spec["parameters"]):
        if isinstance(p, dict):
            doc = ({k: {"ros__parameters": v} for k, v in p.items()} if spec["ros_nodes"]
                   else {spec["name"]: {"ros__parameters": p}})
            f = tmpdir / f"{spec['name']}_{i}.yaml"
            f.write_text(yaml.safe_dump(doc))
            p = str(f)
        out.append(p)
    return out


def _setup(context, *args, **kwargs):  # launch's OpaqueFunction signature: (context, *args, **kwargs)
    path = Path(_resolve(LaunchConfiguration("config").perform(context), config_dir()))
    overrides = split_overrides(LaunchConfiguration("params").perform(context))
    env = environment(path, LaunchConfiguration("transport").perform(context),
                      LaunchConfiguration("domain_id").perform(context))
    actions = [SetEnvironmentVariable(k, v) if v is not None else UnsetEnvironmentVariable(k) for k, v in env.items()]
    # the SHM profile is a Fast DDS one: keep the user's RMW, default to Fast DDS like `scim launch`
    actions.append(SetEnvironmentVariable("RMW_IMPLEMENTATION",
                                          EnvironmentVariable("RMW_IMPLEMENTATION", default_value="rmw_fastrtps_cpp")))
    tmpdir = Path(tempfile.mkdtemp(prefix="scim_launch_"))
    atexit.register(shutil.rmtree, tmpdir, True)  # nodes read their files at start; gone when launch exits
    for spec in node_specs(path, overrides):
        node = Node(package=PACKAGE, executable=spec["executable"],
                    name=None if spec["ros_nodes"] else spec["name"], output="screen",
                    parameters=params_files(spec, tmpdir), remappings=spec["remappings"],
                    arguments=spec["arguments"] or None, additional_env=spec["env"] or None)
        actions.append(node)

        def on_exit(event, _ctx, spec=spec):
            rc = event.returncode
            if (rc != 0 and spec["required"]) or (rc == 0 and spec["end"]):
                return [EmitEvent(event=Shutdown(reason=f"{spec['name']} exited with {rc}"))]
            return None

        actions.append(RegisterEventHandler(OnProcessExit(target_action=node, on_exit=on_exit)))
    return actions


def generate_launch_description():  # -> launch.LaunchDescription
    if not HAVE_LAUNCH:
        raise RuntimeError("ros2 launch is not installed; use `scim launch CONFIG.yaml` instead")
    return LaunchDescription([
        DeclareLaunchArgument("config", default_value="graph_online.yaml",
                              description="launch config (file name in share/scim_ros/config, or a path)"),
        DeclareLaunchArgument("params", default_value="",
                              description="NODE.PARAM=VALUE overrides separated by ';' (e.g. player.bag=bags/x)"),
        DeclareLaunchArgument("transport", default_value="", description="shm | default (empty: from the config)"),
        DeclareLaunchArgument("domain_id", default_value="",
                              description="ROS domain id (empty: from the config, else $ROS_DOMAIN_ID)"),
        OpaqueFunction(function=_setup),
    ])
