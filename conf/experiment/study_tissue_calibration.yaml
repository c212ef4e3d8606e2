# @package _global_
# The tissue study's fixed horizons on the calibration seeds (seed 5000, disjoint from the
# evaluation's 1000): summarize picks s_best per condition here and reports it on study_tissue's
# trials.
defaults:
  - study_tissue

seed: 5000
split: calibration
hydra:
  sweep:
    dir: runs/study/tissue_calibration
  sweeper:
    params:
      strategy: fixed_s5,fixed_s10,fixed_s15,fixed_s20,fixed_s25
