# @package _global_
# Table II (ablation on execution strategies) for the shipped checkpoint: the fixed-horizon sweep
# s in {5, 10, 15, 20, 25} (one fixed config swept over strategy.s; s = 25 is Fixed s_max), then
# TDHD with the checkpoint's calibrated thresholds into the same folder, then the tables:
#   python -m tdhd_rl.evaluate +experiment=ablation hydra.sweep.dir=runs/ablation/fixed
#   python -m tdhd_rl.evaluate checkpoint=checkpoints/pi0_needle.pt strategy=tdhd_pi0_needle hydra.run.dir=runs/ablation/tdhd
#   python -m tdhd_rl.summarize runs/ablation
# (a sweep crosses its parameters, so the TDHD run, which has no s, is its own command.)
# Another checkpoint: checkpoint=<path> and its own thresholds (python -m tdhd_rl.calibrate).
# Fixed s_best is the best of the sweep, picked by summarize.
defaults:
  - override /env: needle
  - override /strategy: fixed

checkpoint: checkpoints/pi0_needle.pt
episodes: 50
hydra:
  mode: MULTIRUN
  sweeper:
    params:
      strategy.s: 5,10,15,20,25
