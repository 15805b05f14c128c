# @package _global_
# Paper section 5.1: complete missing shapes; errors against the truth (synthetic data).
data:
  missing_rate: 0.1
  corrupt_rate: 0.0
  permuted_rate: 0.0
trainer:
  relabel: false
