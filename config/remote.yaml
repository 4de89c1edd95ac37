# Remote site (PHANTOM Premium 1.5 High Force): the shipped gains (pd_teleop/defaults.py SHIPPED_GAINS),
# per axis: stiff in position, the orientation where the gimbals' roll allows it; predicted
# stable on the sampled, delayed loop for round trips up to 8 ms, with a gain margin of 3 up to
# 6 ms (docs/stability.md); the paper's Section IV gains (k_l = 17, d_l = 1.5, k_r = 20, d_r = 7,
# Lambda = 1000) are not stable on a continuous plant held over 1 ms samples.
# Use: ros2 run pd_teleop <node> --ros-args --params-file config/remote.yaml
/remote/controller:
  ros__parameters:
    role: remote
    k_p: 200.0       # stiffness gain of (12) on the position error [N/m]
    k_o: 10.0        # stiffness gain on the orientation error beta~ [N m]
    d_p: 600.0       # damping gain on the position rows of Psi y_dot [N s/m]
    d_o: 64.0        # damping gain on the orientation rows [N m s]
    Lambda: [2000.0, 2000.0, 2000.0, 2000.0, 2000.0, 2000.0, 2000.0]  # filter (11) rates [1/s]
    urdf: phantom_premium_1_5_high_force.urdf
