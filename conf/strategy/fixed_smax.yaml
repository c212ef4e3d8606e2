# Fixed s_max: the whole allowed horizon (s_max = 25, as TDHD's upper bound).
_target_: tdhd_rl.transforms.FixedHorizon
s: 25
num_samples: 1
