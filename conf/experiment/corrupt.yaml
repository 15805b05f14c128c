# @package _global_
# Paper section 5.2: corrupt scans (simulated: occlusion, noise, outliers, rigid motion) plus missing shapes.
data:
  missing_rate: 0.05
  corrupt_rate: 0.1
  permuted_rate: 0.0
trainer:
  use_scans: true
  relabel: false
