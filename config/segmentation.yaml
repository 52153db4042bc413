# segmentation node (scim_ros.ros.nodes.segmentation_node): defaults mirror its PARAMS (test_common checks both ways).
# ros__parameters layout keyed by the node name: `--ros-args --params-file` and `ros2 launch` alike.
segmentation:
  ros__parameters:
    # segmentation checkpoint (.pt); empty = core.segmentation.default_checkpoint_path() ($SCIM_MODEL or cache/models/base_resnet18_v3plus.pt)
    model_path: ""
    # torch device of the network ('cpu', 'cuda', 'cuda:0')
    device: "cpu"
    # torch intra-op threads (0 = torch's default)
    threads: 2
    # colour frames waiting for inference; a full queue drops its oldest frame (counted)
    queue_size: 2
    # frames per inference call (the worker takes up to this many queued frames)
    batch_size: 1
    # publish /scim/semantics/features for every k-th processed frame (0 = never)
    feature_every: 5
    # uncertainty method override ('sml', 'maxlogit', 'entropy'); empty = the checkpoint's
    uncertainty: ""
    # seconds between /scim/status messages
    status_period_s: 2.0
    # input QoS reliability: 'reliable' (default; best-effort loses most large images between processes with Fast DDS's default transport) or 'best_effort'
    qos_reliability: "reliable"
    # input QoS history depth (KEEP_LAST)
    qos_depth: 10
