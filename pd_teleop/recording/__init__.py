"""Session files: MCAP writing and reading, ROS message definitions, session -> arrays."""
