"""needle_robot_sim package."""
