# The demo graph (scim demo): lossless player -> segmentation -> mapper process (mapping, rendering,
# discovery around one map) -> recorder of the pseudo-labels and colour frames for the trainer.
#   scim launch graph_demo.yaml -p player.bag=BAG -p recorder.bag=OUT \
#       -p segmentation.model_path=CKPT -p discovery.model_path=CKPT
launch:
  transport: shm
  domain_id: null
  discovery_range: LOCALHOST
  grace_period_s: 5.0

nodes:
  - name: player
    module: scim_ros.ros.nodes.player_node
    parameters:
      # lossless (the default mode): a frame is done when the mapper has integrated it (paces by the
      # slowest stage)
      - wait_for_topics: ["/scim/map/keyframes"]
        # colour subscribers to wait for before the first frame (segmentation, discovery, recorder): none may miss a frame
        wait_for_subscribers: 3
        start_delay_s: 1.0     # the other topics of those nodes match a moment later
        call_finalize: true

  - name: segmentation
    module: scim_ros.ros.nodes.segmentation_node
    parameters:
      # the features of every frame: the finalize step's dense assignment then needs no second network pass
      # in the mapper (a short trajectory: 150 maps of 96 x 30 x 40 floats, 69 MB)
      - feature_every: 1
        use_sim_time: true   # a replay: every node's clock is the player's /clock (the bag's time)

  # one process, three rclpy nodes sharing one map (see docs/architecture.md)
  - name: mapper
    module: scim_ros.ros.nodes.discovery_node
    ros_nodes: [mapping, rendering, discovery]
    parameters:
      - {mapping: {use_sim_time: true}, rendering: {use_sim_time: true}, discovery: {use_sim_time: true}}

  - name: recorder
    module: scim_ros.ros.nodes.recorder_node
    parameters:
      - use_sim_time: true   # headerless topics (status, class table) stamped in the bag's time
        bag: runs/demo/pseudolabels_bag
        topics:
          - /camera/color/image_raw:sensor_msgs/msg/Image
          - /scim/pseudolabels:sensor_msgs/msg/Image
          - /scim/pseudolabels/classes:std_msgs/msg/String
          - /scim/status:std_msgs/msg/String
        stop_on_topic: ""
        stop_after: ["/scim/pseudolabels/classes:1"]
        stop_delay_s: 2.0
    end: true
