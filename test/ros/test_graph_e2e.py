"""End to end through the ROS graph, one process per node: a tiny synthetic trajectory converted to a
bag, played losslessly, segmented, mapped, finalized and recorded.

Checks: finalize before any frame is refused; every colour frame of the bag gets exactly one
pseudo-label in the recorded bag (with its stamp); finalize while running answers "already
running"; the novel object (a television) gets a novel id (41..) whose pseudo-label IoU with the
ground-truth object is >= 0.5.

The graph runs twice, once per model, each at the resolution it was trained for: the shipped default
model at 320x240 and the suite's small test model of ``core.pretrain`` at 160x120. Every check runs on
both, but the novel-IoU check only on the default model: the test model cannot single out the TV
(its uncertainty barely separates TV and known pixels), which is a limit of that small model, not of
discovery. The shipped model's weights are fixed, so its run does not depend on how a CPU trains.

Knobs for investigating: ``SCIM_E2E_MODEL`` / ``SCIM_E2E_DEFAULT_MODEL`` (another checkpoint for the
small-model / the default-model run), ``SCIM_E2E_CALLS`` (optimisation calls, default 40) and
``SCIM_E2E_SEED`` (discovery seed, default 0), e.g. ``SCIM_E2E_SEED=s pytest test/ros/test_graph_e2e.py -k
"default_model and novel"`` to see the margin over discovery seeds.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

rclpy = pytest.importorskip("rclpy")

from node_graph import Graph, Probe  # noqa: E402

from scim_ros.data import conversions as cv  # noqa: E402
from scim_ros.ros.settings import node_settings  # noqa: E402

pytestmark = [pytest.mark.ros, pytest.mark.slow]
REPO = Path(__file__).resolve().parents[2]
N_FRAMES = 20
# the two models the graph runs with, each at the resolution it was trained for: the suite's small test
# model (trained by the suite) and the shipped default model (when cached: ./scim.sh demo trains it, and
# .ci/run runs the demo before the tests)
MODELS = {"test_model": (160, 120), "default_model": (320, 240)}
NOVEL_ID_GT = 25  # television

# per-node overrides of the settings' defaults for a small, fast run
OVERRIDES = {
    "segmentation": {"threads": 1, "feature_every": 2, "status_period_s": 0.5},
    "mapping": {"voxel_size": 0.05, "threads": 1, "publish_period_s": 0.5, "status_period_s": 0.5},
    "rendering": {"ack_timeout_s": 2.0},   # the default: a params file needs one entry
    "discovery": {"threads": 1, "frame_step": 2, "samples_per_frame": 60, "n_calls": int(os.environ.get("SCIM_E2E_CALLS", "40")),
                  "seed": int(os.environ.get("SCIM_E2E_SEED", "0")), "min_novel_pixels": 200, "out_dir": ""},
}


def write_params(path: Path, node: str, model: Path, **extra: Any) -> Path:
    """The overrides above, in the ros__parameters layout; ``model_path`` for the nodes that load a model."""
    params = {**OVERRIDES[node], **extra}
    if "model_path" in {s.name for s in node_settings(node)}:
        params["model_path"] = str(model)
    path.write_text(yaml.safe_dump({node: {"ros__parameters": params}}))
    return path


def shipped_model() -> Path:
    """The default base model shipped in the package (its weights are fixed, so what the graph finds with it
    depends on the CPU only through float32 rounding)."""
    from scim_ros.perception import manifest

    return manifest.shipped_model_path()


@pytest.fixture(scope="module", params=sorted(MODELS))
def run(request, tmp_path_factory):
    """Run the whole graph once per model; the tests below check what it produced."""
    from scim_ros.adaptation.pretrain import cached_base_model
    from scim_ros.data import bag as bagmod
    from scim_ros.synth.cache import cached_scene

    t_start = time.monotonic()
    W, H = MODELS[request.param]
    # SCIM_E2E_DEFAULT_MODEL / SCIM_E2E_MODEL: run the graph with another checkpoint at that resolution
    env, fallback = (("SCIM_E2E_DEFAULT_MODEL", shipped_model) if request.param == "default_model"
                     else ("SCIM_E2E_MODEL", lambda: cached_base_model("test")))
    model = Path(os.environ[env]) if os.environ.get(env) else fallback()
    tmp = tmp_path_factory.mktemp("e2e")
    scene = cached_scene(0, novel=("television",), n_frames=N_FRAMES, width=W, height=H)[0]
    src = bagmod.convert_scene(scene, tmp / "scene").path
    out_bag = tmp / "pseudolabels"
    params = {n: write_params(tmp / f"{n}.yaml", n, model) for n in OVERRIDES}
    graph = Graph(tmp)
    probe = Probe()
    from scim_ros.perception import segmentation as seg

    result: dict[str, Any] = {"src": src, "out": out_bag, "probe": probe, "graph": graph,
                              "delta": seg.load_checkpoint(model).delta}
    try:
        graph.start("mapper", "scim_ros.ros.nodes.discovery_node",
                    ["--params-file", str(params["mapping"]), "--params-file", str(params["rendering"]),
                     "--params-file", str(params["discovery"])])
        graph.start("segmentation", "scim_ros.ros.nodes.segmentation_node", ["--params-file", str(params["segmentation"])])
        # the classes come last (completion marker): the recorder ends itself after them
        rec_params = tmp / "recorder.yaml"
        rec_params.write_text(yaml.safe_dump({"recorder": {"ros__parameters": {
            "bag": str(out_bag), "stop_on_topic": "", "stop_after": ["/scim/pseudolabels/classes:1"],
            "stop_delay_s": 1.0, "topics": ["/scim/pseudolabels:sensor_msgs/msg/Image",
                                            "/scim/pseudolabels/classes:std_msgs/msg/String",
                                            "/camera/color/image_raw:sensor_msgs/msg/Image",
                                            "/scim/semantics/uncertainty:sensor_msgs/msg/Image"]}}}))
        graph.start("recorder", "scim_ros.ros.nodes.recorder_node", ["--params-file", str(rec_params)])
        assert probe.spin_until(lambda: any(d.get("stage") == "ready" for d in probe.of("discovery"))
                                and any(d.get("stage") == "ready" for d in probe.of("segmentation")), 120, graph), \
            "nodes did not come up"
        result["early_finalize"] = probe.finalize()  # before any frame
        graph.start("player", "scim_ros.ros.nodes.player_node",
                    ["-p", f"bag:={src}", "-p", "mode:=lossless", "-p", "wait_for_subscribers:=3",
                     "-p", "wait_for_topics:=[/scim/map/keyframes]",
                     "-p", "frame_timeout_s:=60.0"])
        assert probe.spin_until(lambda: graph.procs["player"].poll() is not None, 240, graph), \
            "player did not finish:\n" + graph.log("player")[-2000:]
        result["player_rc"] = graph.procs["player"].returncode
        result["first_finalize"] = probe.finalize()
        result["second_finalize"] = probe.finalize()
        done = lambda: [d for d in probe.of("discovery") if d.get("stage") in ("done", "failed")]  # noqa: E731
        assert probe.spin_until(lambda: bool(done()), 300, graph), "discovery did not finish:\n" + graph.log("mapper")[-3000:]
        result["final"] = done()[-1]
        rec = graph.procs["recorder"]
        probe.spin_until(lambda: rec.poll() is not None, 30)  # it stops by itself after the classes
        result["recorder_rc"] = graph.stop("recorder", 30)
        result["seconds"] = time.monotonic() - t_start
        result["logs"] = {n: graph.log(n) for n in graph.procs}
        yield result
    finally:
        graph.stop_all()
        probe.close()


def test_finalize_before_any_frame_is_refused(run):
    r = run["early_finalize"]
    assert not r.success and "no frame" in r.message


def test_finalize_twice(run):
    assert run["player_rc"] == 0, run["logs"]["player"][-2000:]
    assert run["first_finalize"].success, run["first_finalize"].message
    second = run["second_finalize"]
    # the run may (rarely) already be over; then a new run starts, else it is refused
    assert (not second.success and "already running" in second.message) or second.success
    assert run["final"]["stage"] == "done", (run["final"], run["logs"]["mapper"][-3000:])


def test_every_frame_gets_exactly_one_pseudolabel(run):
    from scim_ros.data import bag as bagmod

    assert run["recorder_rc"] == 0, run["logs"]["recorder"][-2000:]
    src_stamps = sorted(s for _t, _ty, s, m in bagmod.read_messages(run["src"], ["/camera/color/image_raw"]))
    assert len(src_stamps) == N_FRAMES
    got = [cv.stamp_to_ns(m.header.stamp) for _t, _ty, _s, m in bagmod.read_messages(run["out"], ["/scim/pseudolabels"])]
    if not run["second_finalize"].success:  # one run: exactly one pseudo-label per frame
        assert sorted(got) == src_stamps, (len(got), len(src_stamps))
    else:
        assert sorted(set(got)) == src_stamps
    colour = [s for _t, _ty, s, _m in bagmod.read_messages(run["out"], ["/camera/color/image_raw"])]
    assert sorted(colour) == src_stamps  # the recording has what the trainer needs: colour + pseudo-labels
    classes = [m for _t, _ty, _s, m in bagmod.read_messages(run["out"], ["/scim/pseudolabels/classes"])]
    assert classes and json.loads(classes[-1].data)
    print(f"\ne2e graph run took {run['seconds']:.1f} s (contended 2-core machine)")


def auroc(pos: np.ndarray, neg: np.ndarray) -> float:
    """P(uncertainty of a random novel pixel > that of a random known pixel), by ranks."""
    from scipy.stats import rankdata

    r = rankdata(np.concatenate([pos, neg]))
    return float((r[: len(pos)].sum() - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


# the default model only: the test model's uncertainty does not single out the TV (see the module docstring)
@pytest.mark.parametrize("run", ["default_model"], indirect=True)
def test_novel_object_gets_a_novel_id(run):
    from scim_ros.data import bag as bagmod

    gt = {s: cv.image_to_numpy(m, "mono16") for _t, _ty, s, m in bagmod.read_messages(run["src"], ["/scim/gt/labels"])}
    pl = {cv.stamp_to_ns(m.header.stamp): cv.image_to_numpy(m, "mono16")
          for _t, _ty, _s, m in bagmod.read_messages(run["out"], ["/scim/pseudolabels"])}
    unc = {cv.stamp_to_ns(m.header.stamp): cv.image_to_numpy(m, "32FC1")
           for _t, _ty, _s, m in bagmod.read_messages(run["out"], ["/scim/semantics/uncertainty"])}
    table = json.loads([m for _t, _ty, _s, m in bagmod.read_messages(run["out"], ["/scim/pseudolabels/classes"])][-1].data)
    novel = sorted(int(k) for k, c in table.items() if c.get("kind") == "novel")
    stamps = sorted(gt)
    g = np.concatenate([(gt[s] == NOVEL_ID_GT).ravel() for s in stamps])
    p = np.concatenate([pl[s].ravel() for s in stamps])
    ious = {n: float(((p == n) & g).sum() / max(((p == n) | g).sum(), 1)) for n in novel}
    best = max(ious.values(), default=0.0)
    # how well the base model's single-frame uncertainty singles out the TV at all
    u = np.concatenate([unc[s].ravel() for s in stamps])
    known = (np.concatenate([gt[s].ravel() for s in stamps]) > 0) & ~g
    sep = auroc(u[g], u[known])
    frac = float(np.mean(u[g] >= run["delta"]))
    print(f"\nnovel ids {novel}; IoU with the television: {ious}; model: AUROC(TV vs known) {sep:.2f}, "
          f"{100 * frac:.0f} % of TV pixels >= delta {run['delta']:.3f}")
    assert novel and min(novel) >= 41, f"no novel class discovered (classes: {table})"
    # fixed weights, so only inference and discovery rounding differ between CPUs: measured 0.79 / 0.91 / 0.83 for
    # discovery seeds 0 / 1 / 2, and 0.79 again for seed 0 with oneDNN held to AVX and ATen's scalar kernels
    assert best >= 0.5, f"best novel IoU with the television {best:.3f} < 0.5: {ious}"
