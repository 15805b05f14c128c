# The original tool's completion: AVS, then 10 shape-wise L-BFGS passes of E_C + 20 E_R.
defaults:
  - rmm_config
  - _self_
completion: rmm
shape_wise:
  refine_missing: true
  energy_scale: none
scans:
  fit: false
  scale: true
  frame: scan
correspondence:
  criterion: paper
