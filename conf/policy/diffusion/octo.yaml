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
octo_hidden: 512           # Octo's head is 256 wide for its 4 x 7 chunk; a 25 x 14 chunk (350 numbers) through
                           # 256 is a bottleneck for noise prediction: 1500 steps on the needle state recipe
                           # gave training / validation loss 0.47 / 0.69 at 256, 0.13 / 0.42 at 512
octo_blocks: 3
