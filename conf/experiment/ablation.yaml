# @package _global_
# Table II (ablation on execution strategies) for the shipped checkpoint and its calibrated TDHD
# thresholds (make train-demo):
#   python -m tdhd_rl.evaluate +experiment=ablation ; python -m tdhd_rl.summarize multirun/<date>/<time>
# Another checkpoint: checkpoint=<path> and its own thresholds (python -m tdhd_rl.calibrate).
# fixed_s25 is Fixed s_max; Fixed s_best is the best of the sweep, picked by summarize.
defaults:
  - override /env: needle

checkpoint: checkpoints/pi0_needle.pt
episodes: 50
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      strategy: fixed_s5,fixed_s10,fixed_s15,fixed_s20,fixed_s25,tdhd_pi0_needle
