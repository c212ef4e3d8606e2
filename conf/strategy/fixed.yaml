# Fixed-horizon baseline: execute the first s actions of every chunk (paper: s in {5,...,25}).
# num_samples: 1 is the cheap single-sample baseline; 2 measures the divergence for analysis.
_target_: tdhd_rl.transforms.FixedHorizon
s: 25
num_samples: 1
