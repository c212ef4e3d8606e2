# The Octo-style family's fields (docs/policy.md, "Diffusion baselines"), added to a flow recipe
# by `- diffusion/octo@_here_` in its defaults (policy=octo, octo_object, octo_object_staged):
# readout tokens that attend to the prefix at every layer, pooled into one embedding, and a
# residual MLP diffusion head (Octo's MLPResNet) over the whole noisy chunk; DDPM training, DDIM
# sampling.
family: octo
diffusion_timesteps: 100
beta_schedule: squaredcos_cap_v2
num_steps: 10
readout_tokens: 4
octo_hidden: 256
octo_blocks: 3
