# The image policy with localization supervision (docs/policy.md, "Localization supervision"):
# pi0 on the three views, each view's stem also giving spatial-softmax keypoints, and a training-
# only head that predicts the objects' positions (the demonstrations' /labels/objects) from them
# and the proprioception, its MSE added to the flow-matching loss. Inference reads the views,
# the instruction and the proprioception only.
defaults:
  - pi0
  - _self_

keypoints_per_view: 8       # spatial-softmax keypoints per view: tokens for the policy, the head's input
stem_strides: []            # each stem conv's stride ([] : all 2, keypoints off an 8x8 map at 64x64; [2,2,1]: 16x16)
localization_weight: 1.0    # weight of the localization loss next to the flow-matching loss
localization_dim: null      # D of /labels/objects (taken from the dataset)
localization_hidden: 128
