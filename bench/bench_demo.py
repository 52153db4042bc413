"""The first ``scim demo`` on a fresh clone: its time and figures, and how much the figures move with the kernels.

A fresh clone differs from a used one only in its cache (scenes) and runs (outputs), so each run here is
``scim demo`` with an empty ``$SCIM_CACHE`` and its own output folder; the environment build is excluded.

- ``native``: the demo as a user runs it (goal: at most 240 s on 2 cores of any x86-64 CPU).
- ``other kernels`` (``--kernels``): the same demo with torch's vectorised kernels off
  (``ATEN_CPU_CAPABILITY=default``) and oneDNN held to SSE4.1 (``ONEDNN_MAX_CPU_ISA=SSE41``). Float32 then
  sums in another order, as it does on a CPU with other vector units: the figures must stay within 2
  points of the native run's (goal: the same base -> adapted figures on every CPU within 2 points).
- baseline measured in the same run: one segmentation pass of the shipped model over the demo's training
  trajectory, so the demo's time is also given in units of the machine's own inference speed.

    python bench/bench_demo.py [--kernels] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
GOAL_S = 240.0
GOAL_POINTS = 2.0


def cpu() -> str:
    with open("/proc/cpuinfo") as f:
        name = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), "?")
    return f"{name}, {os.cpu_count()} cores"


def run_demo(work: Path, tag: str, extra_env: dict[str, str]) -> dict:
    cache, out = work / f"cache_{tag}", work / f"demo_{tag}"
    env = {**os.environ, "SCIM_CACHE": str(cache), **extra_env}
    env.pop("SCIM_MODEL", None)
    t = time.perf_counter()
    res = subprocess.run([sys.executable, "-m", "scim_ros.cli.main", "demo", "--out", str(out)], env=env, cwd=REPO,
                         capture_output=True, text=True)
    wall = time.perf_counter() - t
    if res.returncode != 0:
        sys.exit(f"demo ({tag}) failed with exit {res.returncode}:\n{(res.stdout + res.stderr)[-3000:]}")
    r = json.loads((out / "results.json").read_text())
    figs = {f"{m} {traj} {k}": 100 * r["results"][m][traj][k]
            for m in r["results"] for traj in ("training", "new") for k in ("miou", "out_iou")}
    figs.update({f"pseudo-labels {k}": 100 * r["pseudolabels"][k] for k in ("miou", "out_iou")})
    return {"wall_s": wall, "figures": figs}


def segmentation_pass() -> float:
    """Seconds for the shipped model over the demo's training trajectory (150 frames at 320x240)."""
    import numpy as np

    from scim_ros.data import scene
    from scim_ros.perception import segmentation
    from scim_ros.synth.cache import cached_scene

    traj = cached_scene(0, novel=(25,), n_frames=150, width=320, height=240)[0]
    rgb = np.stack([f.color for f in scene.Scene.open(traj).frames()])
    s = segmentation.load_checkpoint(segmentation.default_checkpoint_path())
    t = time.perf_counter()
    s.predict(rgb, batch_size=4, return_logits=False)
    return time.perf_counter() - t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--kernels", action="store_true", help="also run the demo with other float32 kernels")
    ap.add_argument("--keep", type=Path, default=None, help="keep caches and outputs in this folder")
    args = ap.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="scim_bench_demo_"))
    work.mkdir(parents=True, exist_ok=True)
    print(f"machine: {cpu()}")
    runs = {"native": run_demo(work, "native", {})}
    if args.kernels:
        runs["other kernels"] = run_demo(work, "kernels", {"ATEN_CPU_CAPABILITY": "default",
                                                            "ONEDNN_MAX_CPU_ISA": "SSE41"})
    os.environ["SCIM_CACHE"] = str(work / "cache_native")
    base = segmentation_pass()
    nat = runs["native"]
    print(f"\nbaseline: one segmentation pass over the 150 training frames: {base:.1f} s")
    for tag, r in runs.items():
        print(f"demo ({tag}): {r['wall_s']:.0f} s on an empty cache = {r['wall_s'] / base:.1f} segmentation passes"
              + (f"; goal {GOAL_S:.0f} s: {'met' if r['wall_s'] <= GOAL_S else 'NOT met'}" if tag == "native" else ""))
    names = list(nat["figures"])
    print("\n| figure (%) | " + " | ".join(runs) + (" | difference |" if len(runs) > 1 else " |"))
    print("|---|" + "---|" * (len(runs) + (len(runs) > 1)))
    worst = 0.0
    for n in names:
        vals = [r["figures"][n] for r in runs.values()]
        diff = max(vals) - min(vals)
        worst = max(worst, diff)
        print(f"| {n} | " + " | ".join(f"{v:.1f}" for v in vals) + (f" | {diff:.1f} |" if len(runs) > 1 else " |"))
    if len(runs) > 1:
        print(f"\nlargest difference {worst:.1f} points (goal: within {GOAL_POINTS:.0f}): "
              f"{'met' if worst <= GOAL_POINTS else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
