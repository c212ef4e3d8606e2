# @package _global_
# The study on the tissue suite (docs/results.md, "The study"): the shipped tracked-state policy
# under every execution strategy x delay x disturbances (study_base), 100 trials per cell:
#   python -m tdhd_rl.evaluate +experiment=study_tissue hydra/launcher=joblib hydra.launcher.n_jobs=2
#   python -m tdhd_rl.evaluate +experiment=study_tissue_calibration hydra/launcher=joblib hydra.launcher.n_jobs=2
#   python -m tdhd_rl.study runs/study/tissue runs/study/tissue_calibration --out-dir runs/study/tissue_report
defaults:
  - study_base
  - override /env: tissue

checkpoint: checkpoints/tissue_state.pt
hydra:
  sweep:
    dir: runs/study/tissue
  sweeper:
    params:
      strategy: fixed_s5,fixed_s10,fixed_s15,fixed_s20,fixed_s25,tdhd_tissue_state,agreement_tissue_state,denoising_spread_tissue_state,temporal_ensemble
