# Defaults of scim_ros.ros.nodes.player_node (PARAMS). Same layout for `scim launch` and `ros2 launch`.
player:
  ros__parameters:
    # rosbag2 folder to play
    bag: ''
    # topics to publish (empty: all topics of the bag)
    topics: []
    # 'lossless' (paced by wait_for_topics) or 'realtime' (bag time x rate)
    mode: lossless
    # realtime mode: playback speed factor
    rate: 1.0
    # topic whose messages define frames
    frame_topic: /camera/color/image_raw
    # lossless mode: outputs ('name' or 'name:pkg/msg/Type') whose header stamps acknowledge a frame; empty = no pacing (as fast as possible)
    wait_for_topics: []
    # lossless mode: frames published but not yet acknowledged
    max_in_flight: 2
    # lossless mode: release (and count) a frame not acknowledged in time
    frame_timeout_s: 30.0
    # publisher history depth (reliable, volatile)
    qos_depth: 100
    # publish rosgraph_msgs/Clock with the bag time
    publish_clock: true
    # wait until the frame topic has this many subscribers before starting
    wait_for_subscribers: 1
    # wait until every played topic (not only the frame topic) has wait_for_subscribers subscribers, e.g. for a recorder of all of them
    subscribers_on_all_topics: false
    # how long to wait for subscribers / acknowledging publishers
    startup_timeout_s: 20.0
    # extra settling time before the first message
    start_delay_s: 0.2
    # after the first frame (lossless mode) and at the end, wait up to this long until every reliable subscriber acknowledged every message (0 = no wait)
    delivery_timeout_s: 10.0
    # stop after this many frames (0: whole bag)
    max_frames: 0
    # call the finalize service (std_srvs/Trigger) after the last frame
    call_finalize: false
    # finalize service name
    finalize_service: /scim/finalize
    # how long to wait for the finalize response
    finalize_timeout_s: 600.0
    # std_msgs/Bool (transient-local) set True at the end
    done_topic: /scim/player/done
    # std_msgs/String JSON progress and the done event
    status_topic: /scim/status
    # progress report period
    status_period_s: 1.0
    # exit after the end of the bag (else keep the node alive)
    exit_on_done: true
    # time the done message is served before exiting
    done_linger_s: 1.0
