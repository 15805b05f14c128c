# @package _global_
# Paper section 5.3: mislabelled expressions, relabelled by threshold accepting on E_C.
data:
  missing_rate: 0.0
  corrupt_rate: 0.0
  permuted_rate: 0.5
trainer:
  relabel: true
