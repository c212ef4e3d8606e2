# @package _global_
# Table II (ablation on execution strategies) on the tissue suite for the shipped tissue
# checkpoint: the fixed-horizon sweep (strategy.s; s = 25 is Fixed s_max), then TDHD with its
# calibrated thresholds into the same folder, then the tables:
#   python -m tdhd_rl.evaluate +experiment=tissue_ablation hydra.sweep.dir=runs/tissue_ablation/fixed
#   python -m tdhd_rl.evaluate env=tissue checkpoint=checkpoints/pi0_tissue.pt strategy=tdhd_pi0_tissue hydra.run.dir=runs/tissue_ablation/tdhd
#   python -m tdhd_rl.summarize runs/tissue_ablation
# Fixed s_best is the best of the sweep, picked by summarize.
defaults:
  - override /env: tissue
  - override /strategy: fixed

checkpoint: checkpoints/pi0_tissue.pt
episodes: 50
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      strategy.s: 5,10,15,20,25
