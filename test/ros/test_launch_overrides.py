"""``-p NODE.PARAM=VALUE`` overrides: a key that no node reads is an error naming the known ones."""

from __future__ import annotations

from pathlib import Path

import pytest

from scim_ros.ros import launcher

pytest.importorskip("rclpy")
GRAPH = Path(__file__).resolve().parents[2] / "scim_ros" / "config" / "graph_demo.yaml"


def test_known_overrides_reach_their_node() -> None:
    cfg = launcher.load_config(GRAPH, ["discovery.n_calls=12", "player.bag=x", "mapping.voxel_size=0.05"])
    mapper = next(n for n in cfg.nodes if n.name == "mapper")
    assert {"discovery": {"n_calls": 12}} in mapper.params and {"mapping": {"voxel_size": 0.05}} in mapper.params


@pytest.mark.parametrize("override, message", [
    ("mapper.n_calls=12", "'mapper' runs several nodes .mapping, rendering, discovery.: name the one"),
    ("discovery.n_call=12", "node 'discovery' has no parameter 'n_call' .did you mean 'n_calls'.*; its parameters: "),
    ("player.speed=2", "node 'player' has no parameter 'speed'"),
    ("nobody.x=1", "unknown nodes: \\['nobody'\\]"),
])
def test_unknown_override_is_an_error(override: str, message: str) -> None:
    with pytest.raises(launcher.LaunchError, match=message):
        launcher.load_config(GRAPH, [override])
