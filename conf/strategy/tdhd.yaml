# Trajectory Divergence Horizon Decision (the paper's safety gate).
# s_max = 25 is the paper's; s_min = 5 is the smallest horizon of its fixed-s sweep.
# theta_abs / r_thresh depend on the policy, eps and the action normalization: calibrate them
# with tdhd_rl.transforms.calibrate_thresholds on held-out data (docs/tdhd.md).
_target_: tdhd_rl.transforms.TDHDTransform
theta_abs: 0.5
r_thresh: 3.0
s_min: 5
s_max: 25
xi: 1.0e-6
num_samples: 2
