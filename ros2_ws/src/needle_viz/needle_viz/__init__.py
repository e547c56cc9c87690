"""needle_viz package."""
