"""Recording: expert episodes in the scene written as LeRobot datasets."""
