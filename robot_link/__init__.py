"""robot_link."""
