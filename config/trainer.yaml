# trainer node (scim_ros.ros.nodes.trainer_node): defaults mirror its PARAMS (test_common checks both ways).
# ros__parameters layout keyed by the node name: `--ros-args --params-file` and `ros2 launch` alike.
# Offline: set bag and out (e.g. --ros-args --params-file config/trainer.yaml -p bag:=... -p out:=...).
trainer:
  ros__parameters:
    # recorded rosbag2 with /scim/pseudolabels and /camera/color/image_raw (required)
    bag: ""
    # checkpoint to extend; empty = core.segmentation.default_checkpoint_path()
    base_model: ""
    # adapted checkpoint to write (.pt, required)
    out: ""
    # class table JSON when the bag has no /scim/pseudolabels/classes (empty = the bag's)
    classes_file: ""
    # use at most this many frames of the bag (0 = all)
    max_frames: 0
    # fine-tuning epochs
    epochs: 8
    # learning rate (Adam); 1e-3 for the small CPU model (1e-4 did not learn the novel class, see core.training)
    lr: 0.001
    # frames per batch
    batch_size: 8
    # square random crop in pixels (capped to the image size)
    crop: 192
    # cap iterations per epoch (0 = one pass over the data)
    max_iters_per_epoch: 0
    # keep the BatchNorm statistics of the base model
    freeze_bn: false
    # fine-tune the backbone too, as the paper (beyond the paper: false, the heads only, forgot less)
    train_backbone: false
    # beyond the paper: weight of the loss that keeps the base model's answer where the pseudo-labels are silent (0 = off, the paper)
    distill: 1.0
    # torch device
    device: "cpu"
    # torch threads (0 = torch's default)
    threads: 2
    # seed of the new layer, augmentation and batch order
    seed: 0
    # continue from <out>.state when it exists
    resume: false
