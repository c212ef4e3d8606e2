# The RDT-style baseline on the tissue tracked-state recipe's per-stage action statistics
# (pi05_object_staged), with balance=stage as the tissue policy is trained.
#   python -m tdhd_rl.train suite=tissue 'tasks=[tissue]' policy=rdt_object_staged balance=stage data_dir=data/tissue_suite policy.horizon=25
defaults:
  - pi05_object_staged
  - diffusion/rdt@_here_
  - _self_
