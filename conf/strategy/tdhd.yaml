# Trajectory Divergence Horizon Decision (the paper's safety gate) with TDHD's documented
# defaults (tdhd_rl.transforms.tdhd.DEFAULTS, through strategy/base_tdhd: theta_abs, r_thresh,
# s_min, s_max, xi; num_samples: 2). theta_abs / r_thresh depend on the policy, eps and the action
# normalization: calibrate them for a checkpoint (python -m tdhd_rl.calibrate, docs/tdhd.md),
# which writes a strategy file like tdhd_pi0_needle.yaml. Override any, e.g. strategy.s_max=20.
defaults:
  - base_tdhd
  - _self_
