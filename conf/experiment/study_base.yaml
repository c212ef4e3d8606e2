# @package _global_
# What every cell of the study shares (docs/results.md, "The study"; the suites' experiments
# study_needle / study_tissue add the checkpoint and the strategies): 100 trials on the
# evaluation seeds per cell, inference delay d = 0 / 3 steps (hold, concurrent) x disturbances
# none / eval, one Hydra job per cell in a folder named by its overrides (a re-run keeps the
# finished cells: resume=true). Any launcher runs it unchanged (docs/evaluation.md, "Launchers"):
#   hydra/launcher=joblib hydra.launcher.n_jobs=2    (this machine)
#   hydra/launcher=submitit_slurm ...                (a SLURM cluster; submitit_local to try it here)
#   hydra/launcher=ray                               (a Ray cluster; a local one by default)
episodes: 100
threads: 1
video:
  episodes: 0
hydra:
  mode: MULTIRUN
  sweep:
    subdir: ${hydra:job.override_dirname}
  job:
    config:
      override_dirname:
        exclude_keys: [experiment, threads, device, compile, hydra.launcher.n_jobs]
  sweeper:
    params:
      +delay: d0,hold_d3,concurrent_d3
      +disturbances: none,eval
