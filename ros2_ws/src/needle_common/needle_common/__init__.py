"""Shared ROS plumbing of the needle-steering stack (see docs/architecture.md)."""
