# python -m tdhd_rl.deploy checkpoint=checkpoints/pi0_needle.pt strategy=tdhd_pi0_needle [env.backend=realman ...]
# Runs a trained policy + horizon strategy on the hardware env (docs/hardware.md): homes the
# arms, executes `episodes` episodes chunk by chunk through the safety layer, and writes
# episodes.json into out_dir.
# Types and ranges: tdhd_rl.config_schema.DeployConfig.
defaults:
  - deploy_schema
  - env: hardware
  - strategy: tdhd_pi0_needle
  - _self_

checkpoint: checkpoints/pi0_needle.pt
episodes: 1
hold_steps: 0                # real inference time is spent in wall clock; no simulated holds
jaw_hold: 0                  # > 0: a closing jaw command held this many steps (docs/execution.md, "Jaw closures")
threads: 2
compile: false               # true: the denoiser's per-step head through torch.compile (the latency
                             # check's first, untimed call compiles it; docs/benchmarks.md, "Policy latency")
out_dir: ${hydra:runtime.output_dir}
env:
  observation: null          # null: the checkpoint's observation mode (image, state, image+state); one
                             # that lacks a group the checkpoint reads is an error naming both
