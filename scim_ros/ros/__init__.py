"""The ROS 2 side (the only place that imports rclpy): the nodes (``nodes/``), their settings (``settings``) and
parameter declaration (``params``), QoS (``qos``), stamp synchronisation (``sync``), camera poses (``poses``),
node runtime (``runtime``) and the launcher that starts a graph without ``ros2 launch`` (``launcher``)."""
