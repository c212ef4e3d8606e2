# @package _global_
# The needle study's rows of the image policy (checkpoints/needle_image.pt, make train-needle-image):
# the same cells as study_needle (delay x disturbances, 100 trials each) with its own calibrated
# thresholds (tdhd_needle_image, agreement_needle_image, denoising_spread_needle_image). Real-time
# chunking refuses the estimated object frame this policy predicts in (docs/policy.md).
#   python -m tdhd_rl.evaluate +experiment=study_needle_image hydra/launcher=joblib hydra.launcher.n_jobs=2
#   python -m tdhd_rl.evaluate +experiment=study_needle_image_calibration hydra/launcher=joblib hydra.launcher.n_jobs=2
#   python -m tdhd_rl.study runs/study/needle_image runs/study/needle_image_calibration --out-dir runs/study/needle_image_report
defaults:
  - study_needle

checkpoint: checkpoints/needle_image.pt
hydra:
  sweep:
    dir: runs/study/needle_image
  sweeper:
    params:
      strategy: fixed_s5,fixed_s10,fixed_s15,fixed_s20,fixed_s25,tdhd_needle_image,agreement_needle_image,denoising_spread_needle_image,temporal_ensemble
