# The online SCIM graph: bag player -> pipeline nodes -> recorder.
#   scim launch graph_online.yaml -p player.bag=bags/NAME -p recorder.bag=runs/NAME/outputs
#   ros2 launch scim_ros scim.launch.py config:=graph_online.yaml params:="player.bag=bags/NAME;recorder.bag=runs/NAME/outputs"  (full ROS install)
# Every node starts from its settings' defaults (docs/parameters.md); the dicts below override them and
# `-p NODE.PARAM=VALUE` overrides those. Parameter files (names or paths) may be listed too.
launch:
  transport: shm           # shm: Fast DDS shared memory only (config/fastdds_shm.xml); default: UDP (multi-host)
  domain_id: null          # null: keep $ROS_DOMAIN_ID (or pick one for this launch)
  discovery_range: LOCALHOST
  grace_period_s: 5.0

nodes:
  - name: player
    module: scim_ros.ros.nodes.player_node
    parameters:
      - wait_for_topics: ["/scim/map/keyframes"]   # integrated by the mapper
        # colour subscribers to wait for before the first frame (segmentation, discovery, recorder): none may miss a frame
        wait_for_subscribers: 3
        start_delay_s: 1.0     # the other topics of those nodes match a moment later
        call_finalize: true

  - name: segmentation
    module: scim_ros.ros.nodes.segmentation_node
    parameters:
      - use_sim_time: true   # a replay: every node's clock is the player's /clock (the bag's time)

  # The mapper process: three rclpy nodes (mapping, rendering, discovery) around one map; it is not
  # renamed and its parameters are keyed by those node names (docs/architecture.md).
  - name: mapper
    module: scim_ros.ros.nodes.discovery_node
    ros_nodes: [mapping, rendering, discovery]
    parameters:
      - {mapping: {use_sim_time: true}, rendering: {use_sim_time: true}, discovery: {use_sim_time: true}}

  - name: recorder
    module: scim_ros.ros.nodes.recorder_node
    parameters:
      - use_sim_time: true   # headerless topics (status, class table) stamped in the bag's time
        bag: runs/online/outputs
        topics:
          # the colour frames too: with them this bag is what `scim train` / the trainer node fine-tune on
          - /camera/color/image_raw:sensor_msgs/msg/Image
          - /scim/semantics/labels:sensor_msgs/msg/Image
          - /scim/semantics/uncertainty:sensor_msgs/msg/Image
          - /scim/pseudolabels:sensor_msgs/msg/Image
          - /scim/pseudolabels/classes:std_msgs/msg/String
          - /scim/status:std_msgs/msg/String
        # /scim/finalize answers at once and discovery runs after it: the classes table is the last
        # output, so stop after it rather than on the player's done flag
        stop_on_topic: ""
        stop_after: ["/scim/pseudolabels/classes:1"]
        stop_delay_s: 2.0
    end: true              # the recorder finishing ends the launch
