# @package _global_
# Real-time chunking on the needle study's concurrent delay: fixed s = 25 + RTC and TDHD + RTC
# (TDHD's executed length, RTC's inpainted boundary), disturbances none / eval.
defaults:
  - study_needle

rtc:
  enabled: true
hydra:
  sweep:
    dir: runs/study/needle_rtc
  sweeper:
    params:
      +delay: concurrent_d3
      strategy: fixed_s25,tdhd_needle_state
