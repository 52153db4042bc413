# mapping node (scim_ros.ros.nodes.mapping_node): defaults mirror its PARAMS (test_common checks both ways).
# ros__parameters layout keyed by the node name: `--ros-args --params-file` and `ros2 launch` alike.
mapping:
  ros__parameters:
    # voxel edge in metres (paper: 3 cm)
    voxel_size: 0.03
    # TSDF truncation in voxels
    trunc_voxels: 3.0
    # closest valid depth in metres
    depth_min: 0.1
    # farthest integrated depth in metres
    depth_max: 5.0
    # voxels per block edge (4, 8 or 16)
    block_resolution: 8
    # most voxel blocks (bounds memory; a frame needing more is dropped as map_full)
    block_count: 50000
    # class-count slots per voxel; label ids above it do not vote (counted)
    num_classes: 40
    # device of the map ('CPU:0', 'CUDA:0'; torch's 'cpu', 'cuda' too)
    map_device: "CPU:0"
    # drop blocks farther than this (m) from the camera before each frame; 0 = never
    clear_radius: 0.0
    # Open3D / torch threads of the map (0 = library default)
    threads: 2
    # also synchronise /camera/color/image_raw and integrate colour
    integrate_color: false
    # seconds (wall clock) a frame waits for its other parts before it is dropped
    sync_timeout_s: 10.0
    # most frames waiting for their other parts (oldest dropped first)
    sync_max_pending: 60
    # 'exact': camera info of the same stamp; 'latest': the latest camera info
    camera_info_sync: "exact"
    # synchronised frames waiting for integration (oldest dropped first)
    integrate_queue: 30
    # seconds between /scim/map/voxels messages (0 = never)
    publish_period_s: 1.0
    # TSDF weight a voxel needs to be published
    voxels_weight_threshold: 1.0
    # most share of the time spent on /scim/map/voxels (the extraction takes CPU from integration): after a message that took t s the next waits at least t * (1 / duty - 1) s, whatever publish_period_s says; 1 = no limit
    voxels_max_duty: 0.1
    # how renders find the surface: 'mesh' (marching cubes once per map state + Embree, faster and sub-voxel accurate) or 'raycast' (open3d's TSDF ray caster)
    render_method: "mesh"
    # file of the save / load services (.npz); empty = the services answer failure
    map_path: ""
    # frame of /scim/map/voxels
    frame_id: "map"
    # seconds between /scim/status messages
    status_period_s: 2.0
    # where camera poses come from: 'topic' (pose_topic) or 'tf' (needs tf2_ros)
    pose_source: "topic"
    # pose topic (geometry_msgs/PoseStamped or nav_msgs/Odometry)
    pose_topic: "/camera/pose"
    # type of pose_topic: 'pose_stamped', 'odometry' or 'auto' (from the ROS graph)
    pose_type: "auto"
    # use the nearest pose within this many seconds when no pose has the exact stamp
    pose_tolerance_s: 0.0
    # poses kept for stamp lookup
    pose_buffer: 2000
    # world frame of the TF lookup (pose_source 'tf')
    world_frame: "map"
    # camera optical frame of the TF lookup; empty = the image's header.frame_id
    camera_frame: ""
    # history the TF buffer keeps, seconds (pose_source 'tf'; tf2's default is 10): labels may lag their images by up to this much
    tf_cache_s: 60.0
    # input QoS reliability: 'reliable' (default; best-effort loses most large images between processes with Fast DDS's default transport) or 'best_effort'
    qos_reliability: "reliable"
    # input QoS history depth (KEEP_LAST)
    qos_depth: 10
