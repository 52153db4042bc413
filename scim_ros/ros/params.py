"""Declaring a node's parameters from its settings (:mod:`scim_ros.ros.settings`), with their descriptions.

``config/*.yaml`` and launch configs only override them (``ros__parameters`` layout, so the same files serve
``ros2 launch``); :func:`declare` reads the values back as a plain dict for the core.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

from scim_ros.settings import Setting


def declare(node: Any, params: Iterable[Setting]) -> dict[str, Any]:
    """Declare every parameter on ``node`` (with its description) and return their values."""
    from rcl_interfaces.msg import ParameterDescriptor

    values: dict[str, Any] = {}
    for p in params:
        if not node.has_parameter(p.name):  # use_sim_time is declared by rclpy itself
            # an empty list would be typed BYTE_ARRAY and reject a string list from a params file
            dynamic = isinstance(p.default, (list, tuple)) and len(p.default) == 0
            default = list(p.default) if isinstance(p.default, tuple) else p.default
            node.declare_parameter(p.name, default,
                                   ParameterDescriptor(description=p.description, dynamic_typing=dynamic,
                                                       read_only=p.read_only))
        value = node.get_parameter(p.name).value
        if value is None and isinstance(p.default, (list, tuple)):
            value = list(p.default)  # `name: []` in a params file arrives unset
        values[p.name] = value
    return values
