# @package _global_
# Table I (methods x stages): each trained policy with fixed-horizon execution and with TDHD.
#   python -m tdhd_rl.evaluate +experiment=table1 ; python -m tdhd_rl.summarize multirun/<date>/<time>
defaults:
  - override /env: needle

episodes: 50
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      checkpoint: runs/pi0_needle/policy.pt,runs/pi05_needle/policy.pt
      strategy: fixed_smax,tdhd
