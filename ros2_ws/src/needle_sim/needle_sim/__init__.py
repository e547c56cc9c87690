"""needle_sim package."""
