"""Hardware behind the loop's ports: cameras (and, to come, the dVRK over ROS)."""
