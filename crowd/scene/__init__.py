"""Scene files and the people they place."""
