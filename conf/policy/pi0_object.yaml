# pi0_state predicting its TCP targets in the object frame (PolicyConfig.delta_reference =
# "object"): each arm's target positions (action dims 0-2, 7-9) relative to a tracked point, the
# suite's object_frame (needle: the midpoint for both arms; tissue: the lesion point for the
# grasper, the next connection for the scissors), filled in by train from the suite when
# delta_state_dims is empty. Rotations and jaws stay absolute. docs/policy.md "Action frames".
# relative_tracked=true adds one prefix token per arm, that tracked point minus the arm's TCP
# (docs/policy.md, "Relative geometry tokens"); tried, not better (docs/results.md).
#   python -m tdhd_rl.train policy=pi0_object data_dir=data/needle_state out_dir=runs/pi0_object_needle
# The shipped needle policy adds H = 25, the sample head and expert width 96: make train-needle-state.
defaults:
  - pi0_state
  - _self_

delta_reference: object
delta_action_dims: [0, 1, 2, 7, 8, 9]
delta_state_dims: []   # empty: the suite's object_frame (Suite.object_frame_dims)
relative_tracked: false
relative_state_dims: []    # empty: the suite's (Suite.relative_dims)
relative_tracked_dims: []
