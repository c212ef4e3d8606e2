# Octo-style diffusion baseline on the pi0 image recipe (docs/policy.md, "Diffusion baselines";
# the family's fields: diffusion/octo.yaml).
#   python -m tdhd_rl.train policy=octo data_dir=data/needle
defaults:
  - pi0
  - diffusion/octo@_here_
  - _self_
