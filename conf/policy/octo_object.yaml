# The Octo-style baseline on the shipped needle policy's tracked-state recipe (pi0_object), for
# Table I's rows next to the flow policies; the needle recipe's overrides: make train-needle-octo.
#   python -m tdhd_rl.train policy=octo_object 'tasks=[needle]' data_dir=data/needle_suite policy.horizon=25
defaults:
  - pi0_object
  - diffusion/octo@_here_
  - _self_
