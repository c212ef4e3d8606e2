# @package _global_
# The needle study's rows of the RDT-style diffusion baseline (checkpoints/needle_rdt.pt, make
# train-needle-rdt: the needle state recipe with a DDIM sampler, docs/results.md, "The paper's
# diffusion baselines"): the same cells as study_needle (delay x disturbances, 100 trials each)
# with its calibrated TDHD (tdhd_needle_rdt). The agreement and denoising-spread gates are not
# calibrated for this policy, so they are not swept.
#   python -m tdhd_rl.evaluate +experiment=study_needle_rdt hydra/launcher=joblib hydra.launcher.n_jobs=2
#   python -m tdhd_rl.evaluate +experiment=study_needle_rdt_calibration hydra/launcher=joblib hydra.launcher.n_jobs=2
#   python -m tdhd_rl.study runs/study/needle_rdt runs/study/needle_rdt_calibration --out-dir runs/study/needle_rdt_report
defaults:
  - study_needle

checkpoint: checkpoints/needle_rdt.pt
hydra:
  sweep:
    dir: runs/study/needle_rdt
  sweeper:
    params:
      strategy: fixed_s5,fixed_s10,fixed_s15,fixed_s20,fixed_s25,tdhd_needle_rdt,temporal_ensemble
