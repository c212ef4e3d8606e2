# @package _global_
# The image policy's fixed horizons on the calibration seeds (as study_tissue_calibration):
# summarize picks s_best per condition here and reports it on study_tissue_image's trials.
defaults:
  - study_tissue_image

seed: 5000
split: calibration
hydra:
  sweep:
    dir: runs/study/tissue_image_calibration
  sweeper:
    params:
      strategy: fixed_s5,fixed_s10,fixed_s15,fixed_s20,fixed_s25
