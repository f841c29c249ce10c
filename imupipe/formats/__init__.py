"""Log formats: readers and summaries for MCAP (and, elsewhere, ROS bags and CSV)."""
