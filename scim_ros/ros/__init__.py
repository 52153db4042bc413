"""Thin rclpy shells around the ROS-free core (import rclpy only here)."""
