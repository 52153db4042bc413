"""Settings declared once: the nodes, the CLI, the launch configs and docs/parameters.md all read the dataclasses."""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

from scim_ros import settings
from scim_ros.adaptation.training import TrainConfig
from scim_ros.cli import discover
from scim_ros.discovery.pipeline import DiscoveryConfig
from scim_ros.errors import SettingsError
from scim_ros.ros import launcher
from scim_ros.ros.settings import NODES, PARAMETERS_DOC, node_settings, parameters_markdown

REPO = Path(__file__).resolve().parents[1]


@dataclass
class Toy:
    size: int = settings.setting(3, "a size")
    ratio: float = settings.setting(0.5, "a ratio")
    name: str = settings.setting("a", "a name")
    flag: bool = settings.setting(False, "a flag")
    pair: tuple[int, int] = settings.setting((1, 2), "a range")
    words: list[str] = settings.setting(["x"], "some words")
    computed: float | None = None   # not a setting


def test_settings_of_lists_only_settings_with_their_defaults():
    got = {s.name: s.default for s in settings.settings_of(Toy)}
    assert got == {"size": 3, "ratio": 0.5, "name": "a", "flag": False, "pair": (1, 2), "words": ["x"]}
    a, b = Toy(), Toy()
    a.words.append("y")
    assert b.words == ["x"]   # list defaults are not shared


def test_build_coerces_to_the_default_type_and_names_bad_values():
    t = settings.build(Toy, {"size": 4.0, "ratio": 1, "pair": [3, 4], "other": "ignored"}, computed=2.0)
    assert (t.size, t.ratio, t.pair, t.computed) == (4, 1.0, (3, 4), 2.0)
    assert isinstance(t.size, int) and isinstance(t.ratio, float)
    for bad in ({"size": 1.5}, {"flag": "yes"}, {"pair": "3,4"}, {"ratio": True}):
        with pytest.raises(SettingsError, match=f"setting '{next(iter(bad))}' of Toy"):
            settings.build(Toy, bad)
    with pytest.raises(SettingsError, match=r"unknown setting\(s\) \['sise'\]; known: "):
        settings.check_known({"sise": 1}, [Toy], "toy")
    with pytest.raises(TypeError, match="not a ROS parameter type"):
        settings.setting(None, "no None: 0 or '' mean off")


def test_cli_options_come_from_the_dataclass():
    ap = argparse.ArgumentParser()
    settings.add_arguments(ap, Toy)
    assert settings.from_args(Toy, ap.parse_args([])) == Toy()
    t = settings.from_args(Toy, ap.parse_args(["--size", "7", "--flag", "--pair", "5", "6", "--words", "p", "q"]))
    assert (t.size, t.flag, t.pair, t.words) == (7, True, (5, 6), ["p", "q"])


@pytest.mark.parametrize("node", sorted(NODES))
def test_every_node_setting_is_described_once_and_ros_typed(node):
    names = [s.name for s in node_settings(node)]
    assert len(names) == len(set(names))
    for s in node_settings(node):
        assert s.description.strip(), f"{node}.{s.name} has no description"
        values = s.default if isinstance(s.default, (list, tuple)) else [s.default]
        assert all(isinstance(v, (bool, int, float, str)) for v in values), (node, s.name, s.default)


def test_parameters_doc_is_current():
    assert (REPO / PARAMETERS_DOC).read_text() == parameters_markdown(), "run: python tools/gen_parameters.py"


def test_launch_configs_hold_only_overrides():
    """A value equal to the default in a launch config would be a second place for that default."""
    for path in sorted((REPO / "scim_ros" / "config").glob("graph_*.yaml")):
        for n in yaml.safe_load(path.read_text())["nodes"]:
            module = str(n.get("module", ""))
            known = launcher.known_parameters(module, list(n.get("ros_nodes") or []))
            assert known, f"{path.name}: {n['name']} is not a scim_ros node"
            for p in n.get("parameters") or []:
                assert isinstance(p, dict), f"{path.name}: {n['name']}: parameter files hold no overrides here"
                per_node = p if n.get("ros_nodes") else {next(iter(known)): p}
                for node, values in per_node.items():
                    defaults = {s.name: s.default for s in node_settings(node)} | {"use_sim_time": False}
                    for k, v in values.items():
                        d = list(defaults[k]) if isinstance(defaults[k], tuple) else defaults[k]
                        assert v != d, f"{path.name}: {node}.{k}: {v!r} is the default"
    assert not [p.name for p in (REPO / "scim_ros" / "config").glob("*.yaml") if not p.name.startswith("graph_")]


def test_the_graph_and_scim_discover_run_the_same_discovery():
    args = discover.build_parser().parse_args(["bag", "-o", "out"])
    cli = settings.from_args(DiscoveryConfig, args)
    assert cli == DiscoveryConfig()
    node = {s.name: s.default for s in node_settings("discovery")}
    assert all(node[s.name] == s.default for s in settings.settings_of(DiscoveryConfig))
    trainer = {s.name: s.default for s in node_settings("trainer")}
    assert all(trainer[s.name] == s.default for s in settings.settings_of(TrainConfig))


def test_a_launch_config_dict_with_an_unknown_parameter_is_an_error(tmp_path):
    cfg = tmp_path / "g.yaml"
    cfg.write_text(yaml.safe_dump({"nodes": [{"name": "segmentation", "module": "scim_ros.ros.nodes.segmentation_node",
                                              "parameters": [{"batch_sise": 2}]}]}))
    with pytest.raises(launcher.LaunchError, match="no parameter 'batch_sise' .did you mean 'batch_size'"):
        launcher.load_config(cfg)


def test_one_default_for_the_map():
    """The mapping node, ``scim discover`` and ``SemanticMap`` itself take the map's defaults from MapConfig."""
    import inspect

    from scim_ros.mapping.config import MapConfig
    from scim_ros.mapping.semantic_map import SemanticMap

    node = {s.name: s.default for s in node_settings("mapping")}
    assert all(node[s.name] == s.default for s in settings.settings_of(MapConfig))
    args = discover.build_parser().parse_args(["bag", "-o", "out"])
    assert settings.from_args(MapConfig, args) == MapConfig()
    sig = inspect.signature(SemanticMap).parameters
    kwargs = MapConfig().map_kwargs()
    for name in ("voxel_size", "trunc_voxels", "depth_min", "depth_max", "block_resolution", "block_count",
                 "num_classes", "device", "render_method"):
        assert sig[name].default == kwargs[name], name
