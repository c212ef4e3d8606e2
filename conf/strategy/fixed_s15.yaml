# Fixed horizon s = 15: a fixed-horizon cell the study's sweeps name with the other strategies
# (strategy=fixed_s5,...,tdhd_needle_state; conf/experiment/study_needle.yaml)
defaults:
  - base_fixed
  - _self_

s: 15
