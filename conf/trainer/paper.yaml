# The original tool's completion: AVS, then 10 shape-wise L-BFGS passes of E_C + 20 E_R.
defaults:
  - rmm_config
  - _self_
completion: rmm
refine_missing: true
energy_scale: none
scan_fit: false
scan_scale: true
