# python -m tdhd_rl.collect [suite=needle|tissue] [episodes_per_task=100] [workers=2] [out_dir=data/<suite>]
# Scripted-expert demonstrations, one HDF5 file per successful episode (docs/data.md).
# Types and ranges: tdhd_rl.config_schema.CollectConfig.
defaults:
  - collect_schema
  - _self_

suite: needle
tasks: null                 # null: the suite's subtasks (needle_reach, needle_pick, needle_regrasp)
episodes_per_task: 100      # successful episodes kept per task (the paper: 100 per subtask)
train_fraction: 0.8         # the first 80% of episode indices are "train", the rest "test"
out_dir: data/${suite}
image_size: [64, 64]        # (height, width) of every camera
observation: image          # image: the views and the tracked object state per frame (serves every mode);
                            # state: the tracked state only, nothing rendered (attrs observation=state)
tracker:                    # the tracker model of the tracked state (tdhd_rl.envs.Tracker; docs/envs.md)
  sigma: 0.0005             # [m] position noise std per coordinate
  dropout: 0.0              # probability per refresh that the report holds, tracked_valid False
  latency: 0                # [control steps]
seed: 0                     # episode i of task j, attempt a uses seed + 10000 j + 1000 a + i
perturb:                    # demonstrations with recoveries (tdhd_rl.envs.PerturbedExpert, DART-style)
  rate: 0.0                 # per step and open-jawed arm: probability of a one-step target offset
  scale: 0.003              # offset std [m] (sideways; upward only), limited by the safety filter
  start_steps: 0            # offset every open-jawed arm in the first steps (varied start states)
takeover:                   # demonstrations from a learned policy's states (tdhd_rl.envs.PolicyTakeover)
  checkpoint: null          # a policy.pt: it drives the first k steps (k uniform in [0, max_step]), the expert the rest;
                            # only the expert's part is kept (attrs takeover_step, takeover_checkpoint)
  max_step: 60              # an integer, or per task: {needle_reach: 70, needle_pick: 15, needle_regrasp: 40}
  execute: 10               # actions executed per predicted chunk while the policy drives
max_attempts: 5             # attempts per episode before giving up on it
workers: 2                  # parallel processes (spawned)
export_lerobot: null        # a folder: also export each split as a torchrl LeRobot cache
                            # <folder>/tdhd_rl_<suite>_<split> (LeRobotExperienceReplay, download=False)
hydra:
  job:
    chdir: false
