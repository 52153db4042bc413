"""Declaring a node's parameters from one table (name, default, description).

Each node module keeps its own ``PARAMS`` list of :class:`Param`; ``config/<node>.yaml`` sets them
(``ros__parameters`` layout, so the same files serve ``ros2 launch``). :func:`declare` reads them
back as a plain dict for the core.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Param:
    name: str
    default: Any
    description: str
    # fixed at launch: a file or folder the node reads or writes must not be moved at run time by whoever
    # reaches the graph (``ros2 param set /mapping map_path /etc/x`` then ``/scim/map/save``)
    read_only: bool = False


def declare(node: Any, params: list[Param]) -> dict[str, Any]:
    """Declare every parameter on ``node`` (with its description) and return their values."""
    from rcl_interfaces.msg import ParameterDescriptor

    values: dict[str, Any] = {}
    for p in params:
        if not node.has_parameter(p.name):  # use_sim_time is declared by rclpy itself
            # an empty list would be typed BYTE_ARRAY and reject a string list from a params file
            dynamic = isinstance(p.default, (list, tuple)) and len(p.default) == 0
            node.declare_parameter(p.name, p.default,
                                   ParameterDescriptor(description=p.description, dynamic_typing=dynamic,
                                                       read_only=p.read_only))
        value = node.get_parameter(p.name).value
        if value is None and isinstance(p.default, (list, tuple)):
            value = list(p.default)  # `name: []` in a params file arrives unset
        values[p.name] = value
    return values


def table(params: list[Param]) -> str:
    """Markdown table of a node's parameters (for docs/architecture.md)."""
    rows = ["| parameter | default | description |", "|---|---|---|"]
    rows += [f"| `{p.name}` | `{p.default!r}` | {p.description} |" for p in params]
    return "\n".join(rows)
