# Fixed horizon s = 5 (the paper's sweep s in {5, 10, 15, 20, 25}).
_target_: tdhd_rl.transforms.FixedHorizon
s: 5
num_samples: 1
