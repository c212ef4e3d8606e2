# pi0_object with one row of action statistics per stage (PolicyConfig.stage_stats; docs/policy.md,
# "Per-stage action statistics"): each stage's targets normalized with that stage's own spread, so a
# contact stage's millimetres span the model's output range. train fills stats_instructions from the
# suite. The tissue tracked-state recipe, with its overrides (H = 25, the sample head): make
# train-tissue-state (docs/results.md, "Tracked-state policies").
defaults:
  - pi0_object
  - _self_

stage_stats: true
stats_instructions: []   # empty: the suite's stage instructions, in stage order
