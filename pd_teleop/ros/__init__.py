"""ROS glue shared by the nodes: QoS, parameter table and rows, message conversions, start-up.

Nothing below this package is imported by the math, the site core or the devices' pure
parts; it is the layer between them and ``pd_teleop.nodes``.
"""
