# python -m tdhd_rl.train [suite=needle|tissue] [policy=pi0|pi05] [steps=6000] [data_dir=data/<suite>]
# Offline behaviour cloning with the flow-matching loss on HDF5 demonstrations (docs/data.md,
# "Training"). Types and ranges: tdhd_rl.config_schema.TrainConfig.
defaults:
  - train_schema
  - policy: pi0
  - _self_

suite: needle              # or tissue
data_dir: data/${suite}    # a folder, or a list of folders pooled: [data/needle,data/needle_dart]
tasks: null                # null: the suite's subtasks
out_dir: runs/${policy.variant}_${suite}
seed: 0
steps: 6000               # 20000 overfits the 240 training episodes (docs/results.md)
batch_size: 64
lr: 3.0e-4
weight_decay: 1.0e-4
warmup_steps: 200
ema_decay: 0.999           # the checkpointed policy is the EMA of the weights
eval_every: 500            # validation loss on the test split (EMA weights)
ckpt_every: 500            # atomic checkpoints: training state + the policy for evaluation
log_every: 50
logger: csv                # torchrl logger: csv, or tensorboard (needs the tensorboard package)
augment_shift: 4           # random-shift image augmentation [px] (0: off)
augment_cameras: null      # the cameras it shifts (null: all; [exterior]: not the wrist views, whose shift moves the target against the jaws)
augment_state_noise: 0.0   # Gaussian noise on the proprioception the encoder reads, x each dim's std (0: off; docs/data.md, "Training")
balance: none              # batches: none (every sample alike) or stage (every stage's instruction alike: short contact stages trained as often)
padding: mask              # steps past an episode end: mask (left out of the loss) or hold (trained to hold the last action)
stride: 1                  # keep every stride-th frame of each episode
storage: memory            # or a folder for a disk-backed memmap storage
init_from: null            # a policy.pt to fine-tune (its weights, statistics, vocabulary; same policy group)
init_stem: null            # a stem.pt of python -m tdhd_rl.pretrain: the conv stem and localization head start from it
localization_frames: null  # labelled frames (python -m tdhd_rl.pretrain ... steps=0: a folder or a list) added to the localization loss
localization_frames_batch: 32  # frames per step from them
resume: true               # continue the run in out_dir if it has a checkpoint
threads: 2
device: cpu                # or cuda (cuda:0): policy, loss and batches on the GPU; sampling the data stays on the CPU
hydra:
  job:
    chdir: false
