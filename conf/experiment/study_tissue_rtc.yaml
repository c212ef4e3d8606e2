# @package _global_
# Real-time chunking on the tissue study's concurrent delay: fixed s = 25 + RTC and TDHD + RTC,
# disturbances none / eval.
defaults:
  - study_tissue

rtc:
  enabled: true
hydra:
  sweep:
    dir: runs/study/tissue_rtc
  sweeper:
    params:
      +delay: concurrent_d3
      strategy: fixed_s25,tdhd_tissue_state
