"""needle_model package."""
