# AgreementGate thresholds calibrated for one checkpoint (python -m tdhd_rl.calibrate):
#   checkpoint=checkpoints/tissue_state.pt data_dir=data/tissue_suite split=test
#   observations=1024 quantile=0.95 seed=0
# on those chunks the rule picks a mean executed length of 18.36 steps.
_target_: tdhd_rl.transforms.AgreementGate
theta_abs: 0.111449
r_thresh: 1.78167
s_min: 5
s_max: 25
xi: 1.0e-06
num_samples: 3
spread: to_mean
