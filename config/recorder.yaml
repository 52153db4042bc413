# Defaults of scim_ros.ros.nodes.recorder_node (PARAMS). Same layout for `scim launch` and `ros2 launch`.
recorder:
  ros__parameters:
    # rosbag2 folder to create
    bag: ''
    # 'mcap' or 'sqlite3'
    storage: mcap
    # topics to record: 'name' (type from the graph) or 'name:pkg/msg/Type'
    topics: []
    # record every topic discovered (except ROS internals) when 'topics' is empty
    all_topics: false
    # replace an existing bag (only once the new one is complete)
    force: false
    # subscription history depth (reliable)
    qos_depth: 100
    # bounded queue between subscriptions and the writer
    queue_size: 500
    # how long a full queue may block a callback before the message is dropped
    queue_block_s: 0.5
    # make recorded messages durable at this period
    flush_period_s: 1.0
    # 'header' (header stamp where the type has one) or 'receive' (node clock)
    timestamp: header
    # how often to look for topics whose type is not known yet
    discovery_period_s: 0.5
    # stop after True (Bool) / a 'done' JSON state (String) here; '' = off
    stop_on_topic: /scim/player/done
    # type of stop_on_topic: std_msgs/msg/Bool or std_msgs/msg/String
    stop_on_type: std_msgs/msg/Bool
    # keep recording this long after a stop condition (trailing outputs)
    stop_delay_s: 1.0
    # stop after N messages on a topic: 'topic:N' entries
    stop_after: []
    # stop after this long (0: no limit)
    max_duration_s: 0.0
    # std_msgs/String JSON progress
    status_topic: /scim/status
    # progress report period
    status_period_s: 2.0
