"""``scim launch CONFIG.yaml``: start the node graph, one process per node (see scim_ros.ros.launcher)."""

from __future__ import annotations


def main(argv: list[str]) -> int:
    from scim_ros.ros.launcher import main as launch_main

    return launch_main(argv)
