# discovery node (scim_ros.ros.nodes.discovery_node): defaults mirror its PARAMS (test_common checks both ways).
# ros__parameters layout keyed by the node name: `--ros-args --params-file` and `ros2 launch` alike.
# The discovery process also runs the mapping and rendering nodes: pass config/mapping.yaml and
# config/rendering.yaml as further --params-file arguments (each is keyed by its own node name).
discovery:
  ros__parameters:
    # checkpoint for features of frames that came without them, and its delta; empty = core.segmentation.default_checkpoint_path()
    model_path: ""
    # torch device of that model
    device: "cpu"
    # torch threads (0 = torch's default)
    threads: 2
    # confidence threshold on the rendered uncertainty: 'checkpoint' (the checkpoint's calibrated meta['uncertainty']['delta']), 'percentile' (its meta['uncertainty']['percentile_delta']) or a number, e.g. '-5.5'
    delta: "checkpoint"
    # sample every k-th frame (paper: 5)
    frame_step: 5
    # random feature cells per sampled frame (paper: 100)
    samples_per_frame: 100
    # descriptors fused in the clustering
    descriptors: ["segmentation", "geometric", "visual"]
    # GP optimisation calls of the clustering parameters (paper: 200)
    n_calls: 200
    # at most this many novel classes (ids 41..)
    max_novel: 10
    # pseudo-labelled pixels a novel class needs
    min_novel_pixels: 1000
    # a cluster merges into a known class above this IoU (paper: 0.5)
    iou_threshold: 0.5
    # beyond the paper: a cluster with at least this share of uncertain pixels never merges into a known class (0 = off, the paper's rule)
    keep_uncertain_novel: 0.0
    # beyond the paper: keep the search call with the fewest clusters among those within this of the best objective (0 = the paper's argmax)
    select_tolerance: 0.08
    # HDBSCAN min_cluster_size search range
    min_cluster_size: [2, 100]
    # HDBSCAN min_samples search range
    min_samples: [1, 5]
    # candidate graph of the fast HDBSCAN path (0 = complete graph)
    n_neighbors: 24
    # fewer samples than this is an error
    min_total_samples: 20
    # seed of sampling and optimisation
    seed: 0
    # frames kept for the finalize step (oldest dropped first, counted)
    max_frames: 5000
    # write trace.csv, trace.png and discovery.json of each run here (empty = nowhere)
    out_dir: ""
    # finalize first waits this long for the mapping node to integrate queued frames
    drain_timeout_s: 60.0
    # also publish /scim/clusters
    publish_clusters: true
    # after each published result image wait up to this long for subscribers to acknowledge it (so a reliable recorder loses none; 0 = no wait)
    ack_timeout_s: 2.0
    # input QoS reliability: 'reliable' (default; best-effort loses most large images between processes with Fast DDS's default transport) or 'best_effort'
    qos_reliability: "reliable"
    # input QoS history depth (KEEP_LAST)
    qos_depth: 10
