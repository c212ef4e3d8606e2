# @package _global_
# Table II (ablation on execution strategies) on the tissue suite for the shipped tissue
# checkpoint and its calibrated TDHD thresholds (make train-tissue):
#   python -m tdhd_rl.evaluate +experiment=tissue_ablation ; python -m tdhd_rl.summarize multirun/<date>/<time>
# fixed_s25 is Fixed s_max; Fixed s_best is the best of the sweep, picked by summarize.
defaults:
  - override /env: tissue

checkpoint: checkpoints/pi0_tissue.pt
episodes: 50
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      strategy: fixed_s5,fixed_s10,fixed_s15,fixed_s20,fixed_s25,tdhd_pi0_tissue
