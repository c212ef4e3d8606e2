# python -m tdhd_rl.evaluate checkpoint=runs/pi0_needle/policy.pt [strategy=tdhd|tdhd_pi0_needle|fixed [strategy.s=10]]
#   strategy=agreement|denoising_spread|temporal_ensemble: the other execution strategies (docs/execution.md)
#   python -m tdhd_rl.evaluate --multirun strategy=fixed strategy.s=5,10,15,20,25 seed=0,1,2
#   python -m tdhd_rl.evaluate strategy=tdhd latency=concurrent rtc.enabled=true   # TDHD's length, RTC's boundary
# Rollouts of a checkpoint + a horizon strategy through a torchrl Collector; writes episodes.csv,
# chunks.csv, metrics.json and results.md into out_dir (docs/evaluation.md). Types and ranges are
# checked by tdhd_rl.config_schema.EvaluateConfig.
defaults:
  - evaluate_schema
  - env: needle
  - strategy: tdhd
  - _self_

checkpoint: runs/pi0_needle/policy.pt
episodes: 50                # trials
num_envs: 2                 # envs stepped in one batch
parallel: false             # ParallelEnv (processes) instead of SerialEnv, under one Collector
collector: single           # or multi_sync: MultiSyncCollector, one worker process per env
chunks_per_batch: 8         # collector frames per env per batch
seed: 1000                  # evaluation seeds, disjoint from the demonstrations' (0 .. 3000)
split: evaluation           # evaluation: the reported trials; calibration: trials for choosing s_best
                            # (summarize picks it there; conf/experiment/study_*: seed=5000)
resume: true                # a finished run of the same cell in out_dir is kept, not re-run (a killed
                            # sweep re-run skips its finished cells); another cell's run there is an error
hold_steps: 1               # inference latency: the arm holds its last command this many control
                            # steps per replan (1 step = 33 ms >= the 18 ms K=2 chunk on 2 cores)
latency: hold               # what the arm does during those steps: hold (its last command), or
                            # concurrent (keeps executing the running chunk; the new one takes over
                            # at its step hold_steps; docs/execution.md)
jaw_hold: 0                 # > 0: a closing jaw command and the jaw_hold - 1 steps after it close (one
                            # closure of the rate-limited jaw, >= 4 steps from open; docs/execution.md,
                            # "Jaw closures"); 0: the chunk's jaw commands as sampled
rtc:                        # real-time chunking (Black et al. 2025) on top of any strategy
  enabled: false            # true needs latency=concurrent: the next chunk is inpainted against the running one
  schedule: exp             # soft mask over the overlap: exp (the paper's), linear, ones, zeros (hard masking)
  max_guidance_weight: 5.0  # beta, the clip of the guidance weight (the paper's)
threads: 2
device: cpu                 # or cuda (cuda:0): the policy on the GPU; the envs and the execution stack stay on the CPU
compile: false              # true: the denoiser's per-step head through torch.compile (each batch shape's
                            # first chunk compiles, tens of seconds on a CPU; docs/benchmarks.md, "Policy latency")
out_dir: ${hydra:runtime.output_dir}
env:
  observation: null         # null: the checkpoint's observation mode (image, state, image+state); one
                            # that lacks a group the checkpoint reads is an error naming both
video:                      # multi-view GIFs of env 0's first episodes, in out_dir/videos
  episodes: 2               # 0: none
  every: 2                  # keep every 2nd control step (15 fps)
  scale: 2                  # nearest-neighbour upscaling of the views
