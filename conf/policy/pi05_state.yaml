# pi0.5 reading the tracked object state instead of the camera views (observation mode "state":
# no conv stem, no image tokens): a small policy that trains and runs fast, for the
# execution-strategy study on policies whose perception is not the bottleneck (DESIGN.md,
# "Observation modes"; docs/policy.md). Trains on demonstrations that carry
# ("observation", "tracked"); tracked_dim comes from them.
#   python -m tdhd_rl.train policy=pi05_state out_dir=runs/pi05_state_needle
# Fields: tdhd_rl.modules.PolicyConfig.
variant: pi05
observation: state
tracked_dim: null     # D of ("observation", "tracked"): null takes it from the dataset
tracked_group: 3      # dims per tracked token: one token per tracked 3-D point
horizon: 50
width: 128
expert_width: 48
depth: 3
heads: 4
head_dim: 16
num_steps: 10
num_samples: 2        # K = 2 for TDHD; 1 for the fixed-horizon baselines
eps: 0.1              # z2 = z1 + eps * eta
prediction: velocity  # what the expert's head predicts: velocity (openpi) or sample (the clean chunk; docs/policy.md)
normalization: quantile
