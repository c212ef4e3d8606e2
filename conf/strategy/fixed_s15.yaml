# Fixed horizon s = 15 (the paper's sweep s in {5, 10, 15, 20, 25}).
_target_: tdhd_rl.transforms.FixedHorizon
s: 15
num_samples: 1
