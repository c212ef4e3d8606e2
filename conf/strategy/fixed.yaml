# Fixed-horizon baseline: execute the first s actions of every chunk. s defaults to TDHD's s_max
# (tdhd_rl.transforms.tdhd.DEFAULTS, through strategy/base_fixed): "Fixed s_max". The paper's
# sweep s in {5, 10, 15, 20, 25}: strategy=fixed strategy.s=5,10,15,20,25 (with --multirun).
# num_samples: 1 is the cheap single-sample baseline; strategy.num_samples=2 measures the
# divergence for analysis.
defaults:
  - base_fixed
  - _self_
