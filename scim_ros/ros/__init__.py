"""Thin rclpy shells around :mod:`scim_ros.core` (import rclpy only here)."""
