# Octo-style diffusion baseline (docs/policy.md, "Diffusion baselines"): the pi0 prefix, readout
# tokens that attend to it at every layer, pooled into one embedding, and a residual MLP
# diffusion head (Octo's MLPResNet) over the whole noisy chunk; DDPM training, DDIM sampling.
#   python -m tdhd_rl.train policy=octo data_dir=data/needle
defaults:
  - pi0
  - _self_

family: octo
diffusion_timesteps: 100
beta_schedule: squaredcos_cap_v2
num_steps: 10
readout_tokens: 4
octo_hidden: 256
octo_blocks: 3
