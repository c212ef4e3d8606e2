# @package _global_
# The needle study's disturbance level sweep: needle slip (a held needle's per-step slip
# probability; eval's is 0.02) at 0, 1x, 2x, 4x, the only disturbance, no inference delay,
# 50 trials per cell, on the stages the paper says TDHD helps most (pick, regrasp):
#   python -m tdhd_rl.evaluate +experiment=study_needle_slip hydra/launcher=joblib hydra.launcher.n_jobs=2
#   python -m tdhd_rl.study runs/study/needle_slip --out-dir runs/study/needle_slip_report --level needle_slip
defaults:
  - study_needle

episodes: 50
hydra:
  sweep:
    dir: runs/study/needle_slip
  sweeper:
    params:
      +delay: d0
      +disturbances: none
      env.disturbances.needle_slip: 0.0,0.02,0.04,0.08
      strategy: fixed_s5,fixed_s15,fixed_s25,tdhd_needle_state
