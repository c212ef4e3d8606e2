# python -m tdhd_rl.calibrate checkpoint=runs/pi0_needle/policy.pt [quantile=0.95] [out=conf/strategy/tdhd_mine.yaml]
# TDHD thresholds for one checkpoint from held-out demonstrations (docs/tdhd.md): writes a
# strategy YAML (+ .json summary, + .png plot) that evaluate reads with strategy=<its name>.
# Types and ranges: tdhd_rl.config_schema.CalibrateConfig; s_min, s_max and xi default to TDHD's
# (tdhd_rl.transforms.tdhd.DEFAULTS): override them as s_min=... s_max=... xi=...
defaults:
  - calibrate_schema
  - _self_

checkpoint: runs/pi0_needle/policy.pt
suite: needle               # or tissue
data_dir: data/${suite}
tasks: null                 # null: the suite's subtasks
split: test                 # held-out episodes
observations: 1024          # chunks sampled (one per observation)
batch_size: 64
quantile: 0.95              # each rule alone fires on ~5% of the steps 1 <= i < s_max
seed: 0
threads: 2
out: ${hydra:runtime.output_dir}/tdhd_calibrated.yaml
report_dir: null            # where <name>.json and <name>.png go (null: beside out)
hydra:
  job:
    chdir: false
