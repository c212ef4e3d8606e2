# @package _global_
# A second evaluation seed range (seed 6000: its two envs seeded 6000 / 6001, other trials than
# the evaluation seeds 1000's, the calibration seeds 5000's and this policy's demonstrations', data
# seeds 20000 and 70000) for the tissue image policy's cell where its agreement gate stood above
# s = 15 (docs/results.md, "The study"): the gate, TDHD and the fixed horizons s = 10 / 15 / 20, at
# d = 3 held + eval disturbances. Its own folder, so the first range's rows stay as they were;
# summarize pools both ranges when given both folders.
#   python -m tdhd_rl.evaluate +experiment=study_tissue_image_repeat hydra/launcher=joblib hydra.launcher.n_jobs=2
defaults:
  - study_tissue_image

seed: 6000
hydra:
  sweep:
    dir: runs/study/tissue_image_repeat
  sweeper:
    params:
      +delay: hold_d3
      +disturbances: eval
      strategy: fixed_s10,fixed_s15,fixed_s20,tdhd_tissue_image,agreement_tissue_image
