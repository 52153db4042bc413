"""ROS-free core: every algorithm of the pipeline (numpy / torch / open3d only, never rclpy)."""
