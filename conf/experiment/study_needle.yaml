# @package _global_
# The study on the needle suite (docs/results.md, "The study"): the shipped tracked-state policy
# under every execution strategy x delay x disturbances (study_base), 100 trials per cell:
#   python -m tdhd_rl.evaluate +experiment=study_needle hydra/launcher=joblib hydra.launcher.n_jobs=2
#   python -m tdhd_rl.evaluate +experiment=study_needle_calibration hydra/launcher=joblib hydra.launcher.n_jobs=2
#   python -m tdhd_rl.study runs/study/needle runs/study/needle_calibration --out-dir runs/study/needle_report
# (s_best from the calibration seeds; the paper's s_best, picked on the reported trials, beside it)
defaults:
  - study_base
  - override /env: needle

checkpoint: checkpoints/needle_state.pt
hydra:
  sweep:
    dir: runs/study/needle
  sweeper:
    params:
      strategy: fixed_s5,fixed_s10,fixed_s15,fixed_s20,fixed_s25,tdhd_needle_state,agreement_needle_state,denoising_spread_needle_state,temporal_ensemble
