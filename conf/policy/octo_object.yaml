# The Octo-style baseline on the tracked-state recipe of the shipped state policies (pi0_object):
#   python -m tdhd_rl.train policy=octo_object 'tasks=[needle]' data_dir=data/needle_suite policy.horizon=25
defaults:
  - pi0_object
  - octo
  - _self_
