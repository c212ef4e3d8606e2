# RDT-style diffusion baseline on the pi0.5 image recipe (docs/policy.md, "Diffusion baselines";
# the family's fields: diffusion/rdt.yaml).
#   python -m tdhd_rl.train policy=rdt data_dir=data/needle
defaults:
  - pi05
  - diffusion/rdt@_here_
  - _self_
