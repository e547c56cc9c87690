"""needle_robot package."""
