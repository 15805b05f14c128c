# @package _global_
# Everything this version has at once: missing shapes, corrupt scans and mislabelled expressions.
data:
  missing_rate: 0.1
  corrupt_rate: 0.05
  permuted_rate: 0.25
trainer:
  use_scans: true
  relabel: true
