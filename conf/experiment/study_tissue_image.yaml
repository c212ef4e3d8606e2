# @package _global_
# The tissue study's rows of the image policy (checkpoints/tissue_image.pt, make train-tissue-image):
# the same cells as study_tissue (delay x disturbances, 100 trials each) with its own calibrated
# thresholds (tdhd_tissue_image, agreement_tissue_image, denoising_spread_tissue_image). Real-time
# chunking refuses the estimated object frame this policy predicts in (docs/policy.md).
#   python -m tdhd_rl.evaluate +experiment=study_tissue_image hydra/launcher=joblib hydra.launcher.n_jobs=2
#   python -m tdhd_rl.evaluate +experiment=study_tissue_image_calibration hydra/launcher=joblib hydra.launcher.n_jobs=2
#   python -m tdhd_rl.study runs/study/tissue_image runs/study/tissue_image_calibration --out-dir runs/study/tissue_image_report
defaults:
  - study_tissue

checkpoint: checkpoints/tissue_image.pt
jaw_hold: 6                 # its closures held, as it was measured (docs/results.md, make train-tissue-image)
hydra:
  sweep:
    dir: runs/study/tissue_image
  sweeper:
    params:
      strategy: fixed_s5,fixed_s10,fixed_s15,fixed_s20,fixed_s25,tdhd_tissue_image,agreement_tissue_image,denoising_spread_tissue_image,temporal_ensemble
