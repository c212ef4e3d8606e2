# @package _global_
# Table II (ablation on execution strategies): python -m tdhd_rl.evaluate +experiment=ablation
# then: python -m tdhd_rl.summarize multirun/<date>/<time>
defaults:
  - override /env: needle

episodes: 50
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      strategy: fixed_smax,fixed_s5,fixed_s10,fixed_s15,fixed_s20,fixed_s25,tdhd
