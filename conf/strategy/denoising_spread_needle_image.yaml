# DenoisingSpreadGate thresholds calibrated for one checkpoint (python -m tdhd_rl.calibrate):
#   checkpoint=checkpoints/needle_image.pt data_dir=data/needle_img_suite split=test
#   observations=1024 quantile=0.95 seed=0
# on those chunks the rule picks a mean executed length of 17.62 steps.
_target_: tdhd_rl.transforms.DenoisingSpreadGate
theta_abs: 0.184822
r_thresh: 1.53445
s_min: 5
s_max: 25
xi: 1.0e-06
