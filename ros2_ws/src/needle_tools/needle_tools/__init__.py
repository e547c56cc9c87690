"""needle_tools package."""
