"""Settings declared once: a dataclass field per setting carries its name, default and description.

Each step keeps its settings in one dataclass (``DiscoveryConfig``, ``TrainConfig``, ...). The ROS nodes declare
their parameters from those fields, the CLI builds its options from them, ``config/*.yaml`` holds only values
that differ from them and ``docs/parameters.md`` is generated from them, so a default cannot drift between the
graph, the command line and the documentation.

A field is a setting when it was made with :func:`setting`; plain fields (nested objects, values a caller
computes) are not exposed. Defaults are ROS-parameter types: bool, int, float, str or a list/tuple of one of
them (``0`` / ``""`` mean "off" / "the default" where a setting is optional).
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

from scim_ros.errors import SettingsError

__all__ = ["Setting", "SettingsError", "setting", "settings_of", "coerce", "build", "check_known", "add_arguments",
           "from_args", "markdown_table"]

SCALARS = (bool, int, float, str)


@dataclass(frozen=True)
class Setting:
    """One setting as the nodes, the CLI and the docs see it."""

    name: str
    default: Any
    description: str
    read_only: bool = False   # a ROS parameter fixed at launch (files a node reads or writes)
    owner: str = ""           # the dataclass that declares it


def setting(default: Any, description: str, *, read_only: bool = False) -> Any:
    """A dataclass field that is a user-facing setting (list defaults are copied per instance)."""
    values = default if isinstance(default, (list, tuple)) else [default]
    if not all(isinstance(v, SCALARS) for v in values):
        raise TypeError(f"setting default {default!r} is not a ROS parameter type (bool, int, float, str or a list)")
    meta = {"description": description, "read_only": read_only}
    if isinstance(default, list):
        return dataclasses.field(default_factory=lambda: copy.copy(default), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


def settings_of(cls: type, exclude: Iterable[str] = ()) -> list[Setting]:
    """The settings of a settings dataclass, in declaration order."""
    skip = set(exclude)
    out = []
    for f in dataclasses.fields(cls):
        if "description" not in f.metadata or f.name in skip:
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        out.append(Setting(f.name, default, f.metadata["description"], bool(f.metadata["read_only"]), cls.__name__))
    return out


def coerce(s: Setting, value: Any) -> Any:
    """``value`` in the type of the setting's default (a list for a tuple default is made a tuple)."""
    d = s.default
    try:
        if isinstance(d, (list, tuple)):
            if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
                raise TypeError("a list is needed")
            item = type(d[0]) if len(d) else None
            vals = [item(v) if item is not None and not isinstance(v, item) else v for v in value]
            return tuple(vals) if isinstance(d, tuple) else list(vals)
        if isinstance(d, bool):
            if not isinstance(value, bool):
                raise TypeError("true or false is needed")
            return value
        if isinstance(d, int):
            if isinstance(value, bool) or (isinstance(value, float) and not value.is_integer()):
                raise TypeError("an integer is needed")
            return int(value)
        if isinstance(d, float):
            if isinstance(value, bool):
                raise TypeError("a number is needed")
            return float(value)
        return str(value)
    except (TypeError, ValueError) as exc:
        raise SettingsError(f"setting {s.name!r} of {s.owner}: {value!r} is not valid ({exc}; default {d!r})") from None


def build(cls: type, values: Mapping[str, Any], **fixed: Any) -> Any:
    """An instance of ``cls`` from the values of its settings found in ``values`` (other keys are ignored:
    one node's parameters feed several dataclasses); ``fixed`` sets plain fields."""
    kwargs = {s.name: coerce(s, values[s.name]) for s in settings_of(cls) if s.name in values}
    return cls(**kwargs, **fixed)


def check_known(values: Mapping[str, Any], classes: Iterable[type], what: str) -> None:
    """Unknown keys are an error naming the known ones (a typo must not be silently ignored)."""
    known = {s.name for c in classes for s in settings_of(c)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise SettingsError(f"{what}: unknown setting(s) {unknown}; known: {sorted(known)}")


def add_arguments(parser: argparse.ArgumentParser, cls: type, exclude: Iterable[str] = ()) -> None:
    """``--name`` options (underscores as dashes) for the settings of ``cls``, defaulting to the dataclass."""
    for s in settings_of(cls, exclude):
        flag = "--" + s.name.replace("_", "-")
        text = s.description.replace("%", "%%") + " (default: %(default)s)"
        d = s.default
        if isinstance(d, bool):
            parser.add_argument(flag, dest=s.name, default=d, action=argparse.BooleanOptionalAction, help=text)
        elif isinstance(d, (list, tuple)):
            item = type(d[0]) if len(d) else str
            parser.add_argument(flag, dest=s.name, default=d, type=item, nargs="*", help=text)
        else:
            parser.add_argument(flag, dest=s.name, default=d, type=type(d), help=text)


def from_args(cls: type, args: argparse.Namespace, **fixed: Any) -> Any:
    """The dataclass from options made by :func:`add_arguments`."""
    return build(cls, {k: v for k, v in vars(args).items() if v is not None}, **fixed)


def markdown_table(settings: Iterable[Setting]) -> str:
    """A Markdown table: setting, default, description."""
    rows = ["| setting | default | description |", "|---|---|---|"]
    for s in settings:
        flag = " (read-only)" if s.read_only else ""
        default = json.dumps(list(s.default) if isinstance(s.default, tuple) else s.default)
        rows.append(f"| `{s.name}` | `{default}` | {s.description.replace('|', '/')}{flag} |")
    return "\n".join(rows)
