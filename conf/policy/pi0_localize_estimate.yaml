# The image policy in the estimated object frame (docs/policy.md, "The estimated object frame"):
# pi0_localize whose TCP targets (action dims 0-2, 7-9) are predicted relative to the localization
# head's own estimate of the suite's object frame point (the needle midpoint for both arms), not
# as absolute positions; the estimate (averaged over estimate_cameras, [] = every view) is also one
# prefix token. The head, training-only in pi0_localize, is then part of inference; the inputs stay
# the views, the instruction and the proprioception.
#   python -m tdhd_rl.train policy=pi0_localize_estimate 'policy.estimate_cameras=[left_wrist]' ...
defaults:
  - pi0_localize
  - _self_

delta_reference: estimate
delta_action_dims: [0, 1, 2, 7, 8, 9]
delta_state_dims: []     # empty: the suite's object_frame (Suite.object_frame_dims), indexing the labels' layout
estimate_cameras: []     # the views whose estimates are averaged ([]: all)
