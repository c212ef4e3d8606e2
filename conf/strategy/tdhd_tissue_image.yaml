# TDHDTransform thresholds calibrated for one checkpoint (python -m tdhd_rl.calibrate):
#   checkpoint=runs/image/tissue_est_to1/policy.pt data_dir=data/tissue_img_suite split=test
#   observations=1024 quantile=0.95 seed=0
# on those chunks the rule picks a mean executed length of 18.07 steps.
_target_: tdhd_rl.transforms.TDHDTransform
theta_abs: 0.158524
r_thresh: 1.73295
s_min: 5
s_max: 25
xi: 1.0e-06
num_samples: 2
