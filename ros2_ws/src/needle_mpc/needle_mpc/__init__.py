"""needle_mpc package."""
