"""The ROS 2 nodes of pd_teleop (one node class per executable file)."""
