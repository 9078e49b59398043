"""tracker_core."""
