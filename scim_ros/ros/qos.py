"""QoS profiles of the graph's topics, from the nodes' ``qos_*`` parameters.

:func:`parse_qos` validates without ROS (unit-tested); the profile builders import rclpy lazily."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from scim_ros.settings import setting

RELIABILITIES = ("reliable", "best_effort")
DURABILITIES = ("volatile", "transient_local")


@dataclass
class QosSettings:
    """Input QoS of a node's subscriptions."""

    qos_reliability: str = setting('reliable', "input QoS reliability: 'reliable' (default; best-effort loses most large images between processes with Fast DDS's default transport) or 'best_effort'")
    qos_depth: int = setting(10, 'input QoS history depth (KEEP_LAST)')


def parse_qos(reliability: str, depth: int, durability: str = "volatile") -> tuple[str, int, str]:
    """Validate QoS settings from parameters; raises ValueError naming the parameter."""
    rel = str(reliability).strip().lower().replace("-", "_")
    if rel not in RELIABILITIES:
        raise ValueError(f"qos_reliability must be one of {RELIABILITIES}, not {reliability!r}")
    dur = str(durability).strip().lower().replace("-", "_")
    if dur not in DURABILITIES:
        raise ValueError(f"qos durability must be one of {DURABILITIES}, not {durability!r}")
    if isinstance(depth, bool) or int(depth) != depth or int(depth) < 1:
        raise ValueError(f"qos_depth must be an integer >= 1, not {depth!r}")
    return rel, int(depth), dur


def make_qos(reliability: str = "reliable", depth: int = 10, durability: str = "volatile") -> Any:
    """An rclpy ``QoSProfile`` (KEEP_LAST ``depth``) from validated strings."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    rel, depth, dur = parse_qos(reliability, depth, durability)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if rel == "reliable" else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.VOLATILE if dur == "volatile" else DurabilityPolicy.TRANSIENT_LOCAL,
    )


def qos_from_params(values: dict[str, Any]) -> Any:
    """The input QoS of a node from its ``qos_reliability`` / ``qos_depth`` parameters."""
    return make_qos(values.get("qos_reliability", "reliable"), values.get("qos_depth", 10))


def status_qos() -> Any:
    """``/scim/status`` publishers: reliable, transient-local, depth 10 (a late subscriber gets the last stages)."""
    return make_qos("reliable", 10, "transient_local")


def latched_qos() -> Any:
    """Reliable, transient-local, depth 1: late subscribers still get the last message."""
    return make_qos("reliable", 1, "transient_local")


