# @package _global_
# Table I (methods x stages): each trained policy with fixed-horizon execution and with TDHD.
#   python -m tdhd_rl.evaluate +experiment=table1 ; python -m tdhd_rl.summarize multirun/<date>/<time>
# More methods: checkpoint=checkpoints/pi0_needle.pt,runs/pi05_needle/policy.pt (each TDHD
# strategy calibrated for its checkpoint: python -m tdhd_rl.calibrate).
defaults:
  - override /env: needle

episodes: 50
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      checkpoint: checkpoints/pi0_needle.pt
      strategy: fixed,tdhd_pi0_needle   # fixed: s = 25, Fixed s_max
