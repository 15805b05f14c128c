# Databases drawn from the Surrey Face Model (give its path); ground truth is known.
defaults:
  - data_schema
  - _self_
kind: sfm
path: ../shared/data/sfm_face_3448.npz
identities: 50
expressions: 7
missing_rate: 0.1
identity_dependence: 1.0
performance_noise: 0.25
spatial_variation: 0.0  # > 0: the harder variant (expressions that differ per identity in space)
permuted_rate: 0.0
corrupt_rate: 0.0
drifted_rate: 0.0
drift_mm: 3.0
seed: 0
