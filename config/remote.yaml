# Remote site (PHANTOM Premium 1.5 High Force): the shipped gains (pd_teleop/defaults.py SHIPPED_GAINS),
# stable on the sampled, delayed loop for round trips up to 10 ms with a gain margin of 3
# (docs/stability.md); the paper's Section IV gains (k_l = 17, d_l = 1.5, k_r = 20, d_r = 7,
# Lambda = 1000) are not stable on a continuous plant held over 1 ms samples.
# Use: ros2 run pd_teleop <node> --ros-args --params-file config/remote.yaml
/remote/controller:
  ros__parameters:
    role: remote
    k: 10.0          # stiffness gain k_r [N/m on position, N m on beta~]
    d: 64.0           # damping gain d_r
    Lambda: [2000.0, 2000.0, 2000.0, 2000.0, 2000.0, 2000.0, 2000.0]  # filter (11) rates [1/s]
    urdf: phantom_premium_1_5_high_force.urdf
