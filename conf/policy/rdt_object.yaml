# The RDT-style baseline on the tracked-state recipe of the shipped state policies (pi05_object:
# the object action frame, the tracked state as prefix tokens), for Table I's rows next to them:
#   python -m tdhd_rl.train policy=rdt_object 'tasks=[needle]' data_dir=data/needle_suite policy.horizon=25
defaults:
  - pi05_object
  - rdt
  - _self_
