# pi0 with delta TCP positions (openpi's DeltaActions): the left / right target TCP positions
# (action dims 0-2, 7-9) are predicted relative to the measured ones (state dims 12-14, 18-20);
# rotations and jaws stay absolute. docs/policy.md "Delta actions".
defaults:
  - pi0
  - _self_

delta_action_dims: [0, 1, 2, 7, 8, 9]
delta_state_dims: [12, 13, 14, 18, 19, 20]
