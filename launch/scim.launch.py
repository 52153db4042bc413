"""``ros2 launch scim_ros scim.launch.py [config:=graph_online.yaml]`` (full ROS 2 install).

Builds launch_ros ``Node`` actions from the same YAML launch config that ``scim launch`` reads
(see scim_ros/ros/launcher.py for the format), so both start the same graph: the same nodes,
parameter files, remappings, transport profile, and the same end/required semantics (a required
node failing or the ``end`` node exiting shuts the launch down).
"""

from __future__ import annotations

import os
from pathlib import Path

import yaml

try:  # launch is only present in a full ROS install; the helpers below work without it
    from launch.actions import (
        DeclareLaunchArgument,
        EmitEvent,
        OpaqueFunction,
        RegisterEventHandler,
        SetEnvironmentVariable,
    )
    from launch.event_handlers import OnProcessExit
    from launch.events import Shutdown
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    from launch import LaunchDescription
    HAVE_LAUNCH = True
except ImportError:  # pragma: no cover - exercised where ROS is absent
    HAVE_LAUNCH = False

PACKAGE = "scim_ros"


def config_dir() -> Path:
    """Installed share/scim_ros/config, else the source tree's config/."""
    try:
        from ament_index_python.packages import get_package_share_directory

        return Path(get_package_share_directory(PACKAGE)) / "config"
    except Exception:
        return Path(__file__).resolve().parents[1] / "config"


def _resolve(name: str, base: Path) -> str:
    p = Path(os.path.expanduser(name))
    if p.is_absolute():
        return str(p)
    for cand in (base / p, config_dir() / p, Path.cwd() / p):
        if cand.exists():
            return str(cand)
    return str(base / p)


def node_specs(config_path: str | os.PathLike) -> list[dict]:
    """The enabled nodes of a launch config as plain dicts (name, executable, parameters, ...)."""
    path = Path(config_path)
    data = yaml.safe_load(path.read_text())
    base = path.resolve().parent
    specs = []
    for n in data.get("nodes") or []:
        if not n.get("enabled", True):
            continue
        exe = n.get("executable") or str(n["module"]).rsplit(".", 1)[-1]  # scim_ros.ros.player_node -> player_node
        params = [p if isinstance(p, dict) else _resolve(p, base) for p in n.get("parameters") or []]
        remaps = n.get("remappings") or []
        if isinstance(remaps, dict):
            remaps = list(remaps.items())
        remaps = [tuple(r.split(":=", 1)) if isinstance(r, str) else tuple(r) for r in remaps]
        specs.append({"name": str(n["name"]), "executable": exe, "parameters": params, "remappings": remaps,
                      "env": {str(k): str(v) for k, v in (n.get("env") or {}).items()},
                      "required": bool(n.get("required", True)), "end": bool(n.get("end", False)),
                      # several rclpy nodes in one process: no __node rename, dict params keyed by node name
                      "ros_nodes": [str(r) for r in n.get("ros_nodes") or []]})
    return specs


def launch_options(config_path: str | os.PathLike) -> dict:
    data = yaml.safe_load(Path(config_path).read_text())
    return dict(data.get("launch") or {})


def _keyed_params_file(p: dict) -> str:
    """``{node: {param: value}}`` of a multi-node process as a params file (launch_ros would apply a dict to all)."""
    import tempfile

    fd, name = tempfile.mkstemp(prefix="scim_launch_", suffix=".yaml")
    with os.fdopen(fd, "w") as f:
        yaml.safe_dump({k: {"ros__parameters": v} for k, v in p.items()}, f)
    return name


def _setup(context, *args, **kwargs):  # noqa: ANN001, ANN002, ANN003 - launch's OpaqueFunction signature
    cfg = LaunchConfiguration("config").perform(context)
    path = Path(_resolve(cfg, config_dir()))
    opts = launch_options(path)
    actions = [SetEnvironmentVariable("ROS_AUTOMATIC_DISCOVERY_RANGE", str(opts.get("discovery_range", "LOCALHOST")))]
    if opts.get("domain_id") is not None:
        actions.append(SetEnvironmentVariable("ROS_DOMAIN_ID", str(opts["domain_id"])))
    if str(opts.get("transport", "shm")) == "shm":
        prof = _resolve("fastdds_shm.xml", path.parent)
        actions += [SetEnvironmentVariable("FASTRTPS_DEFAULT_PROFILES_FILE", prof),
                    SetEnvironmentVariable("FASTDDS_DEFAULT_PROFILES_FILE", prof)]
    for spec in node_specs(path):
        params = spec["parameters"]
        if spec["ros_nodes"]:
            params = [_keyed_params_file(p) if isinstance(p, dict) else p for p in params]
        node = Node(package=PACKAGE, executable=spec["executable"],
                    name=None if spec["ros_nodes"] else spec["name"], output="screen",
                    parameters=params, remappings=spec["remappings"],
                    additional_env=spec["env"] or None)
        actions.append(node)

        def on_exit(event, _ctx, spec=spec):  # noqa: ANN001
            rc = event.returncode
            if (rc != 0 and spec["required"]) or (rc == 0 and spec["end"]):
                return [EmitEvent(event=Shutdown(reason=f"{spec['name']} exited with {rc}"))]
            return None

        actions.append(RegisterEventHandler(OnProcessExit(target_action=node, on_exit=on_exit)))
    return actions


def generate_launch_description():  # noqa: ANN201 - returns launch.LaunchDescription
    if not HAVE_LAUNCH:
        raise RuntimeError("ros2 launch is not installed; use `scim launch CONFIG.yaml` instead")
    return LaunchDescription([
        DeclareLaunchArgument("config", default_value="graph_online.yaml",
                              description="launch config (file name in share/scim_ros/config, or a path)"),
        OpaqueFunction(function=_setup),
    ])
