#!/usr/bin/env python3
"""Check that ``colcon build`` of scim_ros gives the install tree ``ros2 run`` / ``ros2 launch`` rely on.

Needs no ROS install: colcon (core + ros + python setup.py support) comes from PyPI into a throwaway
venv when ``colcon`` is not on PATH (downloads, so it is not part of the default test run). Steps:
copy the repo's tracked + untracked-not-ignored files (what a ``git clone`` has) to WS/src/scim_ros,
``colcon list`` (must say ros.ament_python), ``colcon build --packages-select scim_ros`` once plain and
once with ``--symlink-install``, then check each install tree (lib/scim_ros/<console script>, share/
scim_ros/{package.xml,launch,config}, the ament index marker), source its setup.sh and import
scim_ros / load every console-script entry point / run ``lib/scim_ros/scim --help`` with --python
(default: the repo's .venv python, which has rclpy), and evaluate the installed launch file
(test/ros/test_ros_package.py::test_installed_tree, fake launch modules). Prints PASS/FAIL per check;
exits 1 on any FAIL.

    python3 tools/check_colcon.py [--workspace DIR] [--venv DIR] [--python PY] [--keep]
"""

from __future__ import annotations

import argparse
import filecmp
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PKG = "scim_ros"
# setuptools of Ubuntu 24.04 (python3-setuptools), what colcon uses under ROS 2 Jazzy
COLCON_PACKAGES = ["colcon-core", "colcon-ros", "colcon-python-setup-py", "colcon-bash", "colcon-library-path",
                   "colcon-package-selection", "colcon-package-information", "colcon-parallel-executor",
                   "colcon-output", "colcon-recursive-crawl", "colcon-defaults", "ros-jazzy-ament-package"]
SKIP_DIRS = {".venv", "cache", "runs", "bags", "build", "install", "log", "__pycache__", ".git", ".pytest_cache",
             ".ruff_cache"}

results: list[tuple[bool | None, str]] = []
# the shipped launch configs resolve by name inside the installed package, and graph_online.yaml loads
CONFIG_CODE = ("try:\n    from pathlib import Path\n    from scim_ros.ros import launcher as _l\n"
               "    _c = _l.load_config(_l.find_file('graph_online.yaml', Path('/nonexistent')))\n"
               "    _x = _l.find_file(_l.SHM_PROFILE, Path('/nonexistent'))\n"
               "    out['config'] = 'OK ' + str(_c.path) + ';' + str(_x)\n"
               "except Exception as exc:\n    out['config'] = 'ERROR ' + repr(exc)\n")
# run in the installed package: the default base model resolves inside it and loads with its manifest checked
MODEL_CODE = ("import os\nos.environ.pop('SCIM_MODEL', None)\ntry:\n"
              "    from scim_ros.perception import segmentation as _s\n    _p = _s.default_checkpoint_path()\n"
              "    _s.load_checkpoint(_p)\n    out['model'] = 'OK ' + str(_p)\n"
              "except Exception as exc:\n    out['model'] = 'ERROR ' + repr(exc)\n")


def report(ok: bool | None, what: str, detail: str = "") -> bool:
    """Print one check: PASS, FAIL or SKIP (ok is None); ``detail`` only when it did not pass."""
    tag = {True: "PASS", False: "FAIL", None: "SKIP"}[ok]
    results.append((ok, what))
    shown = detail.strip() if ok is not True else ""
    print(f"{tag}  {what}" + ("\n      " + shown.replace("\n", "\n      ") if shown else ""), flush=True)
    return bool(ok)


def run(cmd: list[str], cwd: Path, env: dict[str, str] | None = None, timeout: float = 600) -> subprocess.CompletedProcess:
    shown = " ".join("'<code>'" if "\n" in c else c for c in cmd)
    print(f"  $ {shown}   (in {cwd})", flush=True)
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


def tail(res: subprocess.CompletedProcess, n: int = 2500) -> str:
    return (res.stdout + res.stderr)[-n:]


def find_colcon(venv: Path, make: bool, setuptools_spec: str) -> list[str] | None:
    """``colcon`` from PATH, else from (a new) ``venv``."""
    on_path = shutil.which("colcon")
    if on_path:
        return [on_path]
    exe = venv / "bin" / "colcon"
    if not exe.exists():
        if not make:
            return None
        print(f"colcon is not on PATH: making {venv}", flush=True)
        res = run([sys.executable, "-m", "venv", str(venv)], REPO)
        if res.returncode == 0:
            res = run([str(venv / "bin" / "python"), "-m", "pip", "install", "-q", setuptools_spec, *COLCON_PACKAGES],
                      REPO)
        if res.returncode != 0 or not exe.exists():
            report(False, "install colcon into a venv", tail(res))
            return None
    return [str(exe)]


def colcon_python(colcon: list[str]) -> str:
    """The interpreter colcon runs on (its shebang): it runs setup.py and ends up in the scripts' shebangs."""
    first = Path(colcon[0]).read_text(errors="replace").splitlines()[0]
    return first[2:].strip().split()[0] if first.startswith("#!") else sys.executable


def source_files() -> list[Path]:
    """What a clone has: tracked and untracked-not-ignored files (git), else a filtered walk."""
    try:
        out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=REPO, capture_output=True,
                             check=True).stdout.decode()
        files = [Path(f) for f in out.split("\0") if f]
    except (OSError, subprocess.CalledProcessError):
        files = []
        for root, dirs, names in os.walk(REPO):
            dirs[:] = [d for d in dirs if d not in SKIP_DIRS and not d.endswith(".egg-info")]
            files += [Path(root, n).relative_to(REPO) for n in names if not n.endswith(".pyc")]
    return [f for f in files if (REPO / f).is_file()]


def copy_source(dst: Path) -> None:
    for f in source_files():
        (dst / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / f, dst / f)


def expected_scripts(py: str, src: Path) -> dict[str, str]:
    """Console scripts from setup.py, read by running it with ``setuptools.setup`` captured."""
    code = ("import json, runpy, setuptools\nkw = {}\nsetuptools.setup = lambda **a: kw.update(a)\n"
            "runpy.run_path('setup.py', run_name='__main__')\n"
            "print(json.dumps(dict(e.replace(' ', '').split('=', 1) for e in kw['entry_points']['console_scripts'])))")
    res = subprocess.run([py, "-c", code], cwd=src, capture_output=True, text=True, check=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def sourced_env(install: Path) -> dict[str, str]:
    """The environment after ``. install/setup.sh`` in a clean shell (as a user's terminal would have it)."""
    base = {"PATH": "/usr/local/bin:/usr/bin:/bin", "HOME": os.environ.get("HOME", "/root")}
    res = subprocess.run(["sh", "-c", f'. "{install}/setup.sh" && env -0'], env=base, capture_output=True, check=True)
    return dict(kv.split("=", 1) for kv in res.stdout.decode().split("\0") if "=" in kv)


def check_tree(mode: str, ws: Path, scripts: dict[str, str], runpy_: str, pytest_ok: bool) -> None:
    install = ws / f"install_{mode}"
    prefix = install / PKG
    share = prefix / "share" / PKG
    src = ws / "src" / PKG
    missing = [n for n in scripts if not os.access(prefix / "lib" / PKG / n, os.X_OK)]
    report(not missing, f"[{mode}] lib/{PKG}/<exe> for the {len(scripts)} console scripts (ros2 run)",
           f"missing or not executable: {missing}" if missing else "")
    marker = prefix / "share" / "ament_index" / "resource_index" / "packages" / PKG
    report(marker.is_file(), f"[{mode}] ament index marker share/ament_index/resource_index/packages/{PKG}")
    report((share / "package.xml").is_file() and filecmp.cmp(share / "package.xml", src / "package.xml", shallow=False),
           f"[{mode}] share/{PKG}/package.xml")
    for sub, pats in (("launch", ("*.py",)), ("config", ("*.yaml", "*.xml", "*.rviz"))):
        want = sorted(p.name for pat in pats for p in (src / sub).glob(pat))
        got = sorted(p.name for p in (share / sub).iterdir()) if (share / sub).is_dir() else []
        report(bool(want) and set(want) <= set(got), f"[{mode}] share/{PKG}/{sub}/ has {', '.join(want)}",
               f"installed: {got}" if set(want) - set(got) else "")
    try:
        env = sourced_env(install)
    except subprocess.CalledProcessError as exc:
        report(False, f"[{mode}] . install/setup.sh", exc.stderr.decode()[-2000:])
        return
    report(str(prefix) in env.get("AMENT_PREFIX_PATH", "").split(":"),
           f"[{mode}] setup.sh puts {prefix} on AMENT_PREFIX_PATH", env.get("AMENT_PREFIX_PATH", "<unset>"))
    env.update({k: v for k, v in os.environ.items() if k.startswith(("ROS_", "RMW_", "OMP_"))})
    code = ("import importlib.metadata as md, json, sys\nimport scim_ros\nout = {'file': scim_ros.__file__}\n"
            "eps = [e for e in md.distribution('scim-ros').entry_points if e.group == 'console_scripts']\n"
            "out['entry_points'] = {}\nfor e in eps:\n    try:\n        f = e.load(); out['entry_points'][e.name] = "
            "f.__module__ + ':' + f.__name__\n    except Exception as exc:\n"
            "        out['entry_points'][e.name] = 'ERROR ' + repr(exc)\ntry:\n"
            "    from ament_index_python.packages import get_package_share_directory as g\n"
            "    out['share'] = g('scim_ros')\nexcept ImportError:\n    out['share'] = None\n" + MODEL_CODE +
            "print(json.dumps(out))")
    res = run([runpy_, "-c", code], ws, env)
    if res.returncode != 0:
        report(False, f"[{mode}] import scim_ros from the install tree with {runpy_}", tail(res))
        return
    info = json.loads(res.stdout.strip().splitlines()[-1])
    report(Path(info["file"]).resolve().is_relative_to(ws.resolve()),
           f"[{mode}] import scim_ros comes from the workspace", info["file"])
    bad = {k: v for k, v in info["entry_points"].items() if scripts.get(k) != v}
    report(not bad and set(info["entry_points"]) == set(scripts),
           f"[{mode}] every console-script entry point loads ({len(info['entry_points'])})", json.dumps(bad))
    report(info["model"].startswith("OK ") and Path(info["model"][3:]).resolve().is_relative_to(ws.resolve()),
           f"[{mode}] the shipped default model loads from the install tree (sha256 checked)", info["model"])
    if info["share"] is None:
        report(None, f"[{mode}] get_package_share_directory (ament_index_python is not importable)")
    else:
        report(Path(info["share"]) == share, f"[{mode}] get_package_share_directory('{PKG}') = {info['share']}")
    res = run([runpy_, str(prefix / "lib" / PKG / "scim"), "--help"], ws, env, timeout=120)
    report(res.returncode == 0 and "usage" in res.stdout.lower(), f"[{mode}] lib/{PKG}/scim --help runs", tail(res))
    if not pytest_ok:
        report(None, f"[{mode}] installed launch file (pytest not available or --no-pytest)")
        return
    env["SCIM_ROS_INSTALL"] = str(prefix)
    res = run([runpy_, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--rootdir", str(src),
               str(src / "test" / "ros" / "test_ros_package.py") + "::test_installed_tree"], src, env)
    report(res.returncode == 0 and " passed" in res.stdout,
           f"[{mode}] installed launch file: nodes, parameter files, env (fake launch modules)", tail(res, 1500))


def check_pip_install(ws: Path, runpy_: str) -> None:
    """A non-editable ``pip install`` of the clone into a fresh folder: the package, with its shipped model,
    must work without the sources (nothing found through the repository's location)."""
    src, target = ws / "src" / PKG, ws / "pip_target"
    res = run([runpy_, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--target", str(target),
               str(src)], ws, timeout=900)
    if not report(res.returncode == 0, "pip install (non-editable) of the clone into a fresh folder", tail(res)):
        return
    env = {k: v for k, v in os.environ.items() if k != "SCIM_MODEL"}
    env["PYTHONPATH"] = str(target)
    code = ("import json, scim_ros\nout = {'file': scim_ros.__file__}\n" + MODEL_CODE + CONFIG_CODE
            + "print(json.dumps(out))")
    res = run([runpy_, "-c", code], ws / "pip_target", env)
    info = json.loads(res.stdout.strip().splitlines()[-1]) if res.returncode == 0 else {"file": "", "model": tail(res)}
    report(Path(info["file"]).resolve().is_relative_to(target.resolve()) and info["model"].startswith("OK ")
           and Path(info["model"][3:]).resolve().is_relative_to(target.resolve()),
           "the pip-installed package imports and loads its shipped model (sha256 checked)", json.dumps(info))
    report(info.get("config", "").startswith("OK ")
           and all(Path(f).resolve().is_relative_to(target.resolve()) for f in info["config"][3:].split(";")),
           "the pip-installed package finds its launch configs and transport profile (package data)",
           json.dumps(info))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workspace", type=Path, help="colcon workspace to create (default: a temporary folder)")
    ap.add_argument("--venv", type=Path, default=Path(tempfile.gettempdir()) / "scim_colcon_venv",
                    help="where to make colcon's venv when colcon is not on PATH")
    ap.add_argument("--no-venv", action="store_true", help="fail instead of making a venv when colcon is missing")
    ap.add_argument("--setuptools", default="setuptools==68.1.2", help="setuptools for a new venv (Jazzy: 68.1.2)")
    default_py = REPO / ".venv" / "bin" / "python"
    ap.add_argument("--python", default=str(default_py) if default_py.exists() else None,
                    help="interpreter that runs the installed package (needs its dependencies; default .venv)")
    ap.add_argument("--no-pytest", action="store_true", help="skip the installed launch file check")
    ap.add_argument("--keep", action="store_true", help="keep a temporary workspace")
    args = ap.parse_args(argv)

    colcon = find_colcon(args.venv, not args.no_venv, args.setuptools)
    if colcon is None:
        report(False, "colcon available (on PATH or in --venv)")
        return 1
    cpy = colcon_python(colcon)
    ver = subprocess.run([cpy, "-c", "import colcon_core, setuptools, sys; print(colcon_core.__version__, "
                          "setuptools.__version__, sys.version.split()[0])"], capture_output=True, text=True)
    report(ver.returncode == 0, f"colcon {colcon[0]}: colcon-core, setuptools, python = {ver.stdout.strip()}")
    runpy_ = args.python or cpy
    pytest_ok = not args.no_pytest and subprocess.run([runpy_, "-c", "import pytest"], capture_output=True).returncode == 0

    tmp = args.workspace is None
    ws = Path(tempfile.mkdtemp(prefix="scim_colcon_ws_")) if tmp else args.workspace.resolve()
    try:
        src = ws / "src" / PKG
        if src.exists():
            shutil.rmtree(src)
        src.mkdir(parents=True)
        copy_source(src)
        report((src / "package.xml").is_file(), f"copied the repo to {src}")
        env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
        res = run([*colcon, "list"], ws, env)
        report(res.returncode == 0 and f"{PKG}\t" in res.stdout and "(ros.ament_python)" in res.stdout,
               "colcon list identifies scim_ros as ros.ament_python (package.xml parsed)", tail(res))
        scripts = expected_scripts(cpy, src)
        for mode, extra in (("install", []), ("symlink", ["--symlink-install"])):
            for d in ("build", "install"):
                shutil.rmtree(ws / f"{d}_{mode}", ignore_errors=True)
            res = run([*colcon, "build", "--packages-select", PKG, *extra, "--build-base", f"build_{mode}",
                       "--install-base", f"install_{mode}", "--event-handlers", "console_cohesion+"], ws, env)
            warn = "Failed to parse ROS package manifest" in res.stdout + res.stderr
            ok = report(res.returncode == 0 and not warn, f"colcon build --packages-select {PKG} {' '.join(extra)}",
                        tail(res) if res.returncode or warn else "")
            if ok:
                check_tree(mode, ws, scripts, runpy_, pytest_ok)
        check_pip_install(ws, runpy_)
    finally:
        if tmp and not args.keep:
            shutil.rmtree(ws, ignore_errors=True)
        elif tmp:
            print(f"workspace kept: {ws}")
    failed = [w for ok, w in results if ok is False]
    print(f"{sum(ok is True for ok, _ in results)} passed, {len(failed)} failed, "
          f"{sum(ok is None for ok, _ in results)} skipped")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
