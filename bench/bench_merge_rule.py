"""Pseudo-label quality: the paper's merge rule (baseline) vs keep_uncertain_novel, same run.

Scene: the demo's (seed 0, television, 150 frames, every 2nd used), the embedded base model.
Run: python bench/bench_merge_rule.py
"""
import time

import torch

from scim_ros.adaptation import pretrain
from scim_ros.data.scene import Scene
from scim_ros.discovery.pipeline import DiscoveryConfig, build_records, run_discovery, segmenter_features_fn
from scim_ros.experiments import reporting as experiment
from scim_ros.mapping.semantic_map import SemanticMap
from scim_ros.perception import segmentation
from scim_ros.synth.cache import cached_scene

torch.set_num_threads(1)
t0 = time.time()
seg = segmentation.load_checkpoint(pretrain.cached_base_model("default"))
traj = cached_scene(0, novel=(25,), n_frames=150, width=320, height=240)[0]
frames = [f for i, f in enumerate(Scene.open(traj).frames()) if i % 2 == 0]
gts = [f.labels for f in frames]
m = SemanticMap(voxel_size=0.03)
recs = build_records(frames, seg, m, feature_step=1)
print("records", len(recs), f"{time.time()-t0:.0f}s", flush=True)
surface = m.surface()
for keep in (None, 0.6, 0.7):
    cfg = DiscoveryConfig(delta=seg.delta, n_calls=60, frame_step=2, keep_uncertain_novel=keep)
    res = run_discovery(recs, surface, cfg, features_fn=segmenter_features_fn(seg))
    r = experiment.evaluate_predictions(zip(gts, res.pseudolabels), novel_ids=(25,))
    print(f"keep_uncertain_novel={keep}: pseudo-label mIoU {r['miou']:.3f} out IoU {r['out_iou']:.3f} "
          f"novel {len(res.novel)} merged {res.merged} {time.time()-t0:.0f}s", flush=True)
