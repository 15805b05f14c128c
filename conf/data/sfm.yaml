# Databases drawn from the Surrey Face Model (give its path); ground truth is known.
kind: sfm
path: ../shared/data/sfm_face_3448.npz
identities: 50
expressions: 7
missing_rate: 0.1
identity_dependence: 1.0
performance_noise: 0.25
permuted_rate: 0.0
corrupt_rate: 0.0
drifted_rate: 0.0
drift_mm: 3.0
seed: 0
