# The Octo-style baseline on the shipped tissue policy's tracked-state recipe (pi0_object_staged:
# per-stage action statistics), with balance=stage as that policy is trained.
#   python -m tdhd_rl.train suite=tissue 'tasks=[tissue]' policy=octo_object_staged balance=stage data_dir=data/tissue_suite policy.horizon=25
defaults:
  - pi0_object_staged
  - diffusion/octo@_here_
  - _self_
