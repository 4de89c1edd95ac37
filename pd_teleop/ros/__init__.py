"""ROS glue between the math, the site core and the devices' pure parts (none of which
imports it) and ``pd_teleop.nodes``: QoS, parameters, message conversions, start-up."""
