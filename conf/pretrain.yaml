# python -m tdhd_rl.pretrain [suite=needle|tissue] [policy=pi0_localize] [episodes_per_task=600] [steps=3000]
# Localization pretraining of the image policy's conv stem (docs/policy.md, "Localization
# pretraining"): render labelled frames from scripted-expert episodes (resumable shards), then
# train the stem's spatial-softmax keypoints and the localization head to locate the objects.
# Its stem.pt starts a policy: python -m tdhd_rl.train policy=<the same> init_stem=<out_dir>/stem.pt
# Types and ranges: tdhd_rl.config_schema.PretrainConfig.
defaults:
  - pretrain_schema
  - policy: pi0_localize
  - _self_

suite: needle
tasks: null                  # null: the suite's subtasks (each renders from its own start states)
frames_dir: data/${suite}_frames
episodes_per_task: 600       # expert episodes per task, each a new object placement
episodes_per_shard: 50       # episodes per shard file (a shard is the unit a re-run skips)
render_probability: 0.15     # each observation of an episode is rendered and kept with this probability
train_fraction: 0.9          # the first 90% of each task's shards train, the rest are held out
seed: 50000                  # episode e of shard i of task j uses seed + 1000000 j + episodes_per_shard i + e
takeover:                    # frames of a learned policy's own states (tdhd_rl.data.frames; docs/policy.md)
  checkpoint: null           # a policy.pt: it drives each episode's first k steps (k uniform in [0, max_step]), the expert the rest
  max_step: 60               # an integer, or per task: {needle_reach: 70, needle_pick: 15, needle_regrasp: 40}
  execute: 10                # actions executed per predicted chunk while the policy drives
workers: 2                   # rendering processes (spawned)
out_dir: runs/pretrain_${suite}
steps: 3000                  # 0: render the frames only (e.g. for train's localization_frames)
batch_size: 128
lr: 1.0e-3
weight_decay: 1.0e-4
warmup_steps: 100
augment_shift: 4             # random-shift augmentation [px], as in training
augment_cameras: [exterior]  # the cameras it shifts (a wrist view's shift moves the target against the jaws)
augment_state_noise: 0.0     # Gaussian noise on the proprioception the head reads, x each dim's std (as train's)
eval_every: 250              # held-out localization error [mm] per view
log_every: 50
resume: true                 # continue the run in out_dir from its checkpoint
threads: 2
hydra:
  job:
    chdir: false
