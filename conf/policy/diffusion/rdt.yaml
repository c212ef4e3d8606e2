# The RDT-style family's fields (docs/policy.md, "Diffusion baselines"), added to a flow recipe
# by `- diffusion/rdt@_here_` in its defaults (policy=rdt, rdt_object, rdt_object_staged): the
# action expert's transformer over the chunk tokens (attending to the prefix at every layer, the
# timestep through adaptive norms: DiT's adaLN) predicting the DDPM noise, sampled with
# deterministic DDIM (diffusers' schedulers). TDHD's nearby noises go through the DDIM map.
family: rdt
diffusion_timesteps: 100          # DDPM training timesteps
beta_schedule: squaredcos_cap_v2  # Diffusion Policy's
num_steps: 10                     # DDIM steps at inference (eta = 0)
