"""The rclpy nodes, one module each: convert messages, call the core, publish (console scripts ``<name>_node``)."""
