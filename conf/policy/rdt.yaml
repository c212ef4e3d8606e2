# RDT-style diffusion baseline (docs/policy.md, "Diffusion baselines"): the pi0.5 prefix and the
# action expert's transformer over the chunk tokens (attending to the prefix at every layer, the
# timestep through adaptive norms: DiT's adaLN), trained to predict the DDPM noise, sampled with
# deterministic DDIM (diffusers' schedulers). TDHD's nearby noises go through the DDIM map.
#   python -m tdhd_rl.train policy=rdt data_dir=data/needle
defaults:
  - pi05
  - _self_

family: rdt
diffusion_timesteps: 100          # DDPM training timesteps
beta_schedule: squaredcos_cap_v2  # Diffusion Policy's
num_steps: 10                     # DDIM steps at inference (eta = 0)
