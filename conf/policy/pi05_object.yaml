# pi0_object's action frame (each arm's target TCP positions relative to the suite's tracked
# object_frame point) on pi05_state's model: the proprioception discretized into prefix tokens
# and the flow time through adaptive RMSNorm, quantile normalization (docs/policy.md). The
# pi0.5-style tracked-state policies of docs/results.md ("Tracked-state policies"):
#   python -m tdhd_rl.train policy=pi05_object 'tasks=[needle]' data_dir=data/needle_suite
defaults:
  - pi0_object
  - pi05_state
  - _self_
