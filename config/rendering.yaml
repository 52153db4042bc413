# rendering node (scim_ros.ros.nodes.rendering_node): defaults mirror its PARAMS (test_common checks both ways).
# ros__parameters layout keyed by the node name: `--ros-args --params-file` and `ros2 launch` alike.
rendering:
  ros__parameters:
    # standalone only: saved map to load at start (.npz from /scim/map/save)
    map_path: ""
    # standalone only: Open3D device of the loaded map
    map_device: "CPU:0"
    # render every PoseStamped on /scim/render/request (K from camera info)
    render_requests: false
    # history depth of the render publishers (reliable)
    publish_depth: 100
    # after each published rendering wait up to this long for subscribers to acknowledge it (paces bursts so no reliable subscriber loses one; 0 = no wait)
    ack_timeout_s: 2.0
    # input QoS reliability: 'reliable' (default; best-effort loses most large images between processes with Fast DDS's default transport) or 'best_effort'
    qos_reliability: "reliable"
    # input QoS history depth (KEEP_LAST)
    qos_depth: 10
