# The RDT-style baseline on the pi0.5-style tracked-state recipe (pi05_object: the object action
# frame, the tracked state and the discretized proprioception as prefix tokens), for Table I's
# rows next to the flow policies; the needle recipe's overrides: make train-needle-rdt.
#   python -m tdhd_rl.train policy=rdt_object 'tasks=[needle]' data_dir=data/needle_suite policy.horizon=25
defaults:
  - pi05_object
  - diffusion/rdt@_here_
  - _self_
