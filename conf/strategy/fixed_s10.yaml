# Fixed horizon s = 10 (the paper's sweep s in {5, 10, 15, 20, 25}).
_target_: tdhd_rl.transforms.FixedHorizon
s: 10
num_samples: 1
