# AgreementGate thresholds calibrated for one checkpoint (python -m tdhd_rl.calibrate):
#   checkpoint=checkpoints/tissue_image.pt data_dir=data/tissue_img_suite split=test
#   observations=1024 quantile=0.95 seed=0
# on those chunks the rule picks a mean executed length of 18.31 steps.
_target_: tdhd_rl.transforms.AgreementGate
theta_abs: 0.132805
r_thresh: 1.66905
s_min: 5
s_max: 25
xi: 1.0e-06
num_samples: 3
spread: to_mean
