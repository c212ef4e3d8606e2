# TDHDTransform thresholds calibrated for one checkpoint (python -m tdhd_rl.calibrate):
#   checkpoint=runs/image/tissue_est/policy.pt data_dir=data/tissue_img_suite split=test
#   observations=1024 quantile=0.95 seed=0
# on those chunks the rule picks a mean executed length of 17.75 steps.
_target_: tdhd_rl.transforms.TDHDTransform
theta_abs: 0.133793
r_thresh: 2.04552
s_min: 5
s_max: 25
xi: 1.0e-06
num_samples: 2
