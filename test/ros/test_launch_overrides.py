"""``-p NODE.PARAM=VALUE`` overrides: a key that no node reads is an error naming the known ones."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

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


def test_an_override_takes_its_settings_type() -> None:
    """rclpy refuses an int for a float parameter: ``startup_timeout_s=600`` reaches the node as 600.0."""
    cfg = launcher.load_config(GRAPH, ["player.startup_timeout_s=600", "discovery.n_calls=12.0",
                                       "discovery.min_cluster_size=[2, 50]"])
    player = next(n for n in cfg.nodes if n.name == "player")
    mapper = next(n for n in cfg.nodes if n.name == "mapper")
    got = next(p for p in player.params if isinstance(p, dict) and "startup_timeout_s" in p)["startup_timeout_s"]
    assert got == 600.0 and isinstance(got, float)
    n_calls = [p["discovery"]["n_calls"] for p in mapper.params
               if isinstance(p, dict) and "n_calls" in p.get("discovery", {})][-1]
    assert n_calls == 12 and isinstance(n_calls, int)
    mcs = [p["discovery"]["min_cluster_size"] for p in mapper.params
           if isinstance(p, dict) and "min_cluster_size" in p.get("discovery", {})][-1]
    assert mcs == [2, 50] and yaml.safe_load(yaml.safe_dump(mcs)) == [2, 50], "a list, as a parameters file holds it"


@pytest.mark.parametrize("override, message", [
    ("player.max_frames=abc", "override player.max_frames: setting 'max_frames' .* 'abc' is not valid"),
    ("player.exit_on_done=3", "override player.exit_on_done: .*true or false is needed"),
    ("discovery.n_calls=12.5", "override discovery.n_calls: .*an integer is needed"),
    ("player.wait_for_topics=/a", "override player.wait_for_topics: .*a list is needed"),
])
def test_an_override_of_the_wrong_kind_is_an_error_before_anything_starts(override: str, message: str) -> None:
    with pytest.raises(launcher.LaunchError, match=message):
        launcher.load_config(GRAPH, [override])
