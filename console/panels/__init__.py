"""console/panels."""
