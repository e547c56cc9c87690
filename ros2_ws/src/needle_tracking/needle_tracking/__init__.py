"""needle_tracking package."""
