# pi05_object with one row of action statistics per stage, as pi0_object_staged is for pi0
# (docs/policy.md, "Per-stage action statistics"): the pi0.5-style tissue tracked-state recipe.
defaults:
  - pi0_object_staged
  - pi05_state
  - _self_
