# Built-in synthetic faces (no data files needed); ground truth is known.
defaults:
  - data_schema
  - _self_
kind: synthetic
identities: 12
expressions: 6
missing_rate: 0.2
identity_dependence: 1.0
performance_noise: 0.25
spatial_variation: 0.0  # > 0: the harder variant (expressions that differ per identity in space)
permuted_rate: 0.0
corrupt_rate: 0.0
drifted_rate: 0.0
drift_mm: 3.0
seed: 0
