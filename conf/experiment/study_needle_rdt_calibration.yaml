# @package _global_
# The RDT-style policy's fixed horizons on the calibration seeds (as study_needle_calibration):
# summarize picks s_best per condition here and reports it on study_needle_rdt's trials.
defaults:
  - study_needle_rdt

seed: 5000
split: calibration
hydra:
  sweep:
    dir: runs/study/needle_rdt_calibration
  sweeper:
    params:
      strategy: fixed_s5,fixed_s10,fixed_s15,fixed_s20,fixed_s25
