# @package _global_
# The tissue study's rows of the RDT-style diffusion baseline (checkpoints/tissue_rdt.pt, make
# train-tissue-rdt; docs/results.md, "The paper's diffusion baselines"): the same cells as
# study_tissue (delay x disturbances, 100 trials each) with its calibrated TDHD (tdhd_tissue_rdt),
# its closures held (jaw_hold: 6, docs/execution.md "Jaw closures": without the hold a long
# horizon's unfinished closures, not its open loop, decide the tissue cells). The agreement and
# denoising-spread gates are not calibrated for this policy, so they are not swept.
#   python -m tdhd_rl.evaluate +experiment=study_tissue_rdt hydra/launcher=joblib hydra.launcher.n_jobs=2
#   python -m tdhd_rl.evaluate +experiment=study_tissue_rdt_calibration hydra/launcher=joblib hydra.launcher.n_jobs=2
#   python -m tdhd_rl.study runs/study/tissue_rdt runs/study/tissue_rdt_calibration --out-dir runs/study/tissue_rdt_report
defaults:
  - study_tissue

checkpoint: checkpoints/tissue_rdt.pt
jaw_hold: 6
hydra:
  sweep:
    dir: runs/study/tissue_rdt
  sweeper:
    params:
      strategy: fixed_s5,fixed_s10,fixed_s15,fixed_s20,fixed_s25,tdhd_tissue_rdt,temporal_ensemble
