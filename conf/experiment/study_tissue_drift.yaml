# @package _global_
# The tissue study's disturbance level sweep: boundary drift (the connection boundary's drift
# under traction; eval's is 0.004) at 0, 1x, 2x, 4x, the only disturbance, no inference delay,
# 50 trials per cell, on the stage the paper says TDHD helps most (resection):
#   python -m tdhd_rl.evaluate +experiment=study_tissue_drift hydra/launcher=joblib hydra.launcher.n_jobs=2
#   python -m tdhd_rl.study runs/study/tissue_drift --out-dir runs/study/tissue_drift_report --level boundary_drift
defaults:
  - study_tissue

episodes: 50
hydra:
  sweep:
    dir: runs/study/tissue_drift
  sweeper:
    params:
      +delay: d0
      +disturbances: none
      env.disturbances.boundary_drift: 0.0,0.004,0.008,0.016
      strategy: fixed_s5,fixed_s15,fixed_s25,tdhd_tissue_state
