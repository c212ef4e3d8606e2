# pi0_localize_estimate with one row of action statistics per stage (as pi0_object_staged is to
# pi0_object; docs/policy.md, "Per-stage action statistics"): the image policy in the estimated
# object frame, each stage's targets normalized with that stage's own spread. The tissue image
# recipe, with its overrides: make train-tissue-image (docs/results.md).
defaults:
  - pi0_localize_estimate
  - _self_

stage_stats: true
stats_instructions: []   # empty: the suite's stage instructions, in stage order
