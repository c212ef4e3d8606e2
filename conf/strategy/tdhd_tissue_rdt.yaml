# TDHDTransform thresholds calibrated for one checkpoint (python -m tdhd_rl.calibrate):
#   checkpoint=runs/tissue_rdt/policy.pt data_dir=data/tissue_suite split=test
#   observations=1024 quantile=0.95 seed=0
# on those chunks the rule picks a mean executed length of 17.16 steps.
_target_: tdhd_rl.transforms.TDHDTransform
theta_abs: 0.127767
r_thresh: 1.60371
s_min: 5
s_max: 25
xi: 1.0e-06
num_samples: 2
