"""Benchmark of the clustering search (paper step 4): fast path vs the plain approach, side by side.

Plain approach = what a straightforward implementation does per optimisation call: build the dense
fused matrix and run ``hdbscan.HDBSCAN(metric="precomputed")`` from scratch (same optimiser, same
settings, same seed). Each configuration runs in its own subprocess so its peak memory (ru_maxrss) is
its own. At sizes where the plain approach is too slow for the whole budget it runs ``--plain-calls``
calls and its total is extrapolated: scales + n_calls x mean call seconds + the optimiser seconds of
the fast run (the same optimiser) -- printed as "extrapolated".

    python bench/bench_clustering.py --sizes 5000 10000 20000 --calls 200 --plain-full 5000
    python bench/bench_clustering.py --sizes 2000 --calls 30 --plain-full 2000     # quick
    python bench/bench_clustering.py --gp-overhead 200                            # optimiser only
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "test" / "discovery"))  # planted.py: the tests' synthetic descriptors


def _worker(args: argparse.Namespace) -> None:
    import numpy as np
    import torch

    torch.set_num_threads(args.threads)
    from planted import planted_descriptors

    from scim_ros.discovery.search import ClusterSearch

    d = planted_descriptors(args.n, seed=args.seed)
    cs = ClusterSearch(n_calls=args.calls, seed=args.seed, fast=args.mode == "fast", n_neighbors=args.k,
                       mst_neighbors=args.mst_k)
    t0 = time.perf_counter()
    cs.fit(d["descs"], d["confident"], d["labels"])
    total = time.perf_counter() - t0
    from sklearn.metrics import v_measure_score

    out = {"n": args.n, "mode": args.mode, "calls": args.calls, "total_s": total, **cs.timing_,
           "best": cs.best_objective_, "best_params": cs.best_params_, "weights": cs.weights_,
           "mean_call_s": float(np.mean([r["seconds"] for r in cs.trace_])),
           "cached_calls": int(sum(r["cached"] for r in cs.trace_)),
           "v_measure_truth": float(v_measure_score(d["truth"], cs.labels_)),
           "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}
    print("RESULT " + json.dumps(out))


def _run(n: int, mode: str, calls: int, a: argparse.Namespace) -> dict:
    cmd = [sys.executable, __file__, "--worker", "--n", str(n), "--mode", mode, "--calls", str(calls),
           "--seed", str(a.seed), "--threads", str(a.threads), "--k", str(a.k), "--mst-k", str(a.mst_k)]
    p = subprocess.run(cmd, capture_output=True, text=True, env=os.environ.copy())
    for line in p.stdout.splitlines():
        if line.startswith("RESULT "):
            return json.loads(line[7:])
    raise RuntimeError(f"worker failed ({' '.join(cmd)}):\n{p.stderr[-3000:]}")


def _gp_overhead(calls: int, seed: int) -> None:
    """Optimiser-only seconds on a cheap 5-D objective: gp_minimize defaults vs our settings."""
    import warnings

    import numpy as np
    from planted import planted_descriptors
    from skopt import gp_minimize
    from skopt.space import Integer, Real

    from scim_ros.discovery.search import ClusterSearch

    warnings.simplefilter("ignore")
    dims = [Integer(2, 100), Integer(1, 5), Real(0, 1), Real(0, 1)]

    def f(x):
        return float(-np.exp(-((x[0] - 40) / 30) ** 2 - ((x[1] - 3) / 2) ** 2 - ((x[2] - .3) / .3) ** 2
                             - ((x[3] - .6) / .3) ** 2))

    t0 = time.perf_counter()
    r = gp_minimize(f, dims, n_calls=calls, random_state=seed)
    t_def = time.perf_counter() - t0
    print(f"gp_minimize defaults        : {t_def:7.1f} s for {calls} calls (objective ~0 s), best {r.fun:.4f}")
    # ours: the optimiser seconds of a real ClusterSearch on a tiny problem (evaluations excluded)
    d = planted_descriptors(400, dims=(16, 6, 4), n_classes=5, n_novel=1, seed=seed)
    cs = ClusterSearch(n_calls=calls, seed=seed).fit(d["descs"], d["confident"], d["labels"])
    print(f"ClusterSearch optimiser     : {cs.timing_['optimiser']:7.1f} s for {calls} calls "
          f"(EI, sampling {cs.n_points} pts, GP refit every {cs.gp_refit_every}, 1 BLAS thread)"
          f" -> {t_def / max(cs.timing_['optimiser'], 1e-9):.1f}x less")


def _agreement(n: int, settings: int, a: argparse.Namespace) -> None:
    """How often the sparse fast path gives the same clusters as plain hdbscan (random settings)."""
    import numpy as np
    import torch
    from sklearn.metrics import adjusted_rand_score

    torch.set_num_threads(a.threads)
    from planted import planted_descriptors

    from scim_ros.discovery.distance import FusedDistance, compute_scales
    from scim_ros.discovery.graph import FusedGraph
    from scim_ros.discovery.hdbscan import plain_hdbscan, same_partition
    from scim_ros.discovery.search import simplex_from_unit

    d = planted_descriptors(n, seed=a.seed)
    alphas = compute_scales(d["descs"], d["confident"], d["labels"])
    g = FusedGraph(d["descs"], alphas, n_neighbors=a.k)
    rng = np.random.default_rng(a.seed)
    same, aris = 0, []
    for _ in range(settings):
        mcs, ms = int(rng.integers(2, 101)), int(rng.integers(1, 6))
        w = dict(zip(d["descs"], simplex_from_unit(rng.random(len(d["descs"]) - 1))))
        fast = g.cluster(w, mcs, ms, a.mst_k)
        plain = plain_hdbscan(d["descs"], FusedDistance(alphas, w), mcs, ms)
        same += same_partition(fast, plain)
        aris.append(adjusted_rand_score(plain, fast))
    print(f"{n:6d} sparse (k={a.k}, mst_k={a.mst_k}) vs plain on {settings} random settings: identical partition "
          f"{same}/{settings}, ARI mean {np.mean(aris):.4f} min {np.min(aris):.4f}", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[5000, 10000, 20000])
    ap.add_argument("--calls", type=int, default=200)
    ap.add_argument("--plain-full", type=int, nargs="*", default=[5000],
                    help="sizes at which the plain approach runs the whole budget (else --plain-calls)")
    ap.add_argument("--plain-calls", type=int, default=3)
    ap.add_argument("--no-plain", action="store_true")
    ap.add_argument("--gp-overhead", type=int, default=0, help="only measure the optimiser overhead (calls)")
    ap.add_argument("--agree", type=int, default=8, help="random settings for the sparse-vs-plain agreement")
    ap.add_argument("--agree-n", type=int, default=5000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--k", type=int, default=16)
    ap.add_argument("--mst-k", type=int, default=10)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--n", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--mode", choices=["fast", "plain"], help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.worker:
        _worker(a)
        return 0
    if a.gp_overhead:
        _gp_overhead(a.gp_overhead, a.seed)
        return 0
    if a.agree and not a.no_plain:
        _agreement(a.agree_n, a.agree, a)
    print(f"clustering search benchmark: calls={a.calls} seed={a.seed} torch threads={a.threads} "
          f"k={a.k} mst_k={a.mst_k} load={os.getloadavg()[0]:.1f} (shared machine: timings are contended)")
    print(f"{'n':>6} {'mode':>5} {'calls':>5} {'total s':>9} {'graph s':>8} {'eval s/call':>11} {'opt s':>7} "
          f"{'best':>7} {'V(truth)':>8} {'peakMB':>7}  note")
    for n in a.sizes:
        fast = _run(n, "fast", a.calls, a)
        print(f"{n:6d} {'fast':>5} {a.calls:5d} {fast['total_s']:9.1f} {fast['graph']:8.1f} "
              f"{fast['mean_call_s']:11.3f} {fast['optimiser']:7.1f} {fast['best']:7.4f} "
              f"{fast['v_measure_truth']:8.3f} {fast['peak_rss_mb']:7.0f}  cached calls {fast['cached_calls']}",
              flush=True)
        if a.no_plain:
            continue
        full = n in a.plain_full
        pc = a.calls if full else a.plain_calls
        plain = _run(n, "plain", pc, a)
        if full:
            total, note = plain["total_s"], "full budget"
        else:
            total = plain["scales"] + a.calls * plain["mean_call_s"] + fast["optimiser"]
            note = f"extrapolated from {pc} calls"
        print(f"{n:6d} {'plain':>5} {pc:5d} {total:9.1f} {'-':>8} {plain['mean_call_s']:11.3f} "
              f"{plain['optimiser']:7.1f} {plain['best'] if full else float('nan'):7.4f} "
              f"{plain['v_measure_truth'] if full else float('nan'):8.3f} {plain['peak_rss_mb']:7.0f}  {note}")
        line = f"{n:6d} ratio plain/fast total {total / fast['total_s']:.1f}x"
        if full:
            line += f"; best objective fast - plain = {fast['best'] - plain['best']:+.4f} (same optimiser, seed, budget)"
        print(line, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
