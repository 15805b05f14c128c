# Built-in synthetic faces (no data files needed); ground truth is known.
kind: synthetic
identities: 12
expressions: 6
missing_rate: 0.2
identity_dependence: 1.0
seed: 0
