# pi0.5-style flow-matching VLA: discretized proprioception in the prefix, flow time through
# adaptive RMSNorm. Fields: tdhd_rl.modules.PolicyConfig (docs/policy.md).
variant: pi05
image_size: [64, 64]
horizon: 50
tokens_per_view: 16
width: 256
expert_width: 48
depth: 4
heads: 4
head_dim: 16
num_steps: 10
num_samples: 2        # K = 2 for TDHD; 1 for the fixed-horizon baselines
eps: 0.1              # z2 = z1 + eps * eta
prediction: velocity  # what the expert's head predicts: velocity (openpi) or sample (the clean chunk; docs/policy.md)
normalization: quantile
