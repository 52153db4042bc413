"""The package's import contract: layers by step of the method, no circles, rclpy only in ros/, no private names
of another module (what import-linter would check, written against the AST so it needs no extra tool)."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "scim_ros"
# lowest first: a subpackage may import its own and lower layers only
LAYERS = ["<root>", "models", "data", "synth", "perception", "mapping", "discovery", "evaluation", "adaptation",
          "ros", "experiments", "cli"]
ROOT_MODULES = {"scim_ros", "scim_ros.allocator", "scim_ros.errors", "scim_ros.settings"}


def modules() -> dict[str, Path]:
    out = {}
    for f in PKG.rglob("*.py"):
        parts = f.relative_to(PKG.parent).with_suffix("").parts
        out[".".join(parts).removesuffix(".__init__")] = f
    return out


MODULES = modules()


@functools.cache
def parsed(path: Path) -> ast.Module:
    """Each file is parsed once for all the checks."""
    return ast.parse(path.read_text())


def layer(module: str) -> str:
    parts = module.split(".")
    return "<root>" if module in ROOT_MODULES or len(parts) == 1 else parts[1]


def imports(path: Path) -> list[tuple[str, list[str], int]]:
    """(imported scim_ros module, names taken from it, line) for every import, function-local ones too."""
    out = []
    for node in ast.walk(parsed(path)):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for a in node.names:
                full = f"{node.module}.{a.name}"
                if full in MODULES:
                    out.append((full, [], node.lineno))
                elif node.module.startswith("scim_ros"):
                    out.append((node.module, [a.name], node.lineno))
        elif isinstance(node, ast.Import):
            out += [(a.name, [], node.lineno) for a in node.names if a.name.startswith("scim_ros")]
    return out


def test_every_subpackage_has_a_layer():
    assert {layer(m) for m in MODULES} <= set(LAYERS)


def test_no_relative_imports():
    bad = [f"{m}:{n.lineno}" for m, f in MODULES.items() for n in ast.walk(parsed(f))
           if isinstance(n, ast.ImportFrom) and n.level]
    assert not bad, bad


def test_no_upward_imports():
    bad = []
    for m, f in MODULES.items():
        for target, _, line in imports(f):
            if LAYERS.index(layer(target)) > LAYERS.index(layer(m)):
                bad.append(f"{m}:{line} imports {target} ({layer(m)} is below {layer(target)})")
    assert not bad, "\n".join(bad)


def test_no_import_circles():
    graph = {m: {t for t, _, _ in imports(f) if t in MODULES and t != m} for m, f in MODULES.items()}
    # a package's __init__ is imported by its modules implicitly: drop edges into package inits
    inits = {m for m, f in MODULES.items() if f.name == "__init__.py"}
    graph = {m: {t for t in ts if t not in inits} for m, ts in graph.items()}
    state: dict[str, int] = {}
    cycles = []

    def visit(m: str, stack: list[str]) -> None:
        state[m] = 1
        for t in sorted(graph[m]):
            if state.get(t) == 1:
                cycles.append(" -> ".join(stack[stack.index(t):] + [t]) if t in stack else f"{m} -> {t}")
            elif t not in state:
                visit(t, stack + [t])
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m, [m])
    assert not cycles, "\n".join(cycles)


def test_rclpy_only_in_ros():
    bad = []
    for m, f in MODULES.items():
        if layer(m) == "ros":
            continue
        for node in ast.walk(parsed(f)):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            bad += [f"{m}:{node.lineno} imports {n}" for n in names if n.split(".")[0] in ("rclpy", "tf2_ros")]
    assert not bad, bad


def private_uses(files: dict[str, Path]) -> list[str]:
    bad = []
    for m, f in files.items():
        aliases = {}
        tree = parsed(f)
        for target, names, line in imports(f):
            bad += [f"{m}:{line} imports {target}.{n}" for n in names if n.startswith("_") and not n.startswith("__")]
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("scim_ros"):
                for a in node.names:
                    if f"{node.module}.{a.name}" in MODULES:
                        aliases[a.asname or a.name] = f"{node.module}.{a.name}"
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("scim_ros") and a.asname:
                        aliases[a.asname] = a.name
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                bad.append(f"{m}:{node.lineno} uses {aliases[node.value.id]}.{node.attr}")
    return bad


def test_no_private_names_of_other_modules():
    assert not private_uses(MODULES), "\n".join(private_uses(MODULES))


def test_tests_benchmarks_and_tools_use_public_names_only():
    root = PKG.parent
    files = {str(f.relative_to(root)): f for d in ("test", "bench", "tools") for f in (root / d).rglob("*.py")}
    bad = private_uses(files)
    assert not bad, "\n".join(bad)


@pytest.mark.parametrize("sub", [s for s in LAYERS if s not in ("<root>",)])
def test_each_subpackage_says_what_it_is_for(sub):
    init = PKG / sub / "__init__.py"
    assert init.is_file() and ast.get_docstring(parsed(init)), f"scim_ros/{sub}/__init__.py docstring"


def test_one_errors_module():
    """Every exception of the package is declared in scim_ros/errors.py and derives from ScimError."""
    from scim_ros import errors

    elsewhere = [f"{m}.{n.name}" for m, f in MODULES.items() if m != "scim_ros.errors"
                 for n in parsed(f).body if isinstance(n, ast.ClassDef) and n.name.endswith("Error")]
    assert not elsewhere, elsewhere
    classes = [v for v in vars(errors).values() if isinstance(v, type) and issubclass(v, Exception)]
    assert len(classes) > 20 and all(issubclass(c, errors.ScimError) for c in classes)
